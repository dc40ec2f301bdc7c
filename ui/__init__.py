"""Qt views of the console models. No logic of their own."""
