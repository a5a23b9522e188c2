"""What a user runs: the command line and its commands."""
