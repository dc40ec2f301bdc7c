"""The simulated slave robot. It talks to the console only over the wire (console.wire.protocol)."""
