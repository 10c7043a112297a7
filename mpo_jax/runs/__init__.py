"""The run engine: everything between a command and the trainer of an algorithm."""
