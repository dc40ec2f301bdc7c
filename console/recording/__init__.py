"""Session recordings: the MCAP recorder, the console's recording of a session, and replay."""
