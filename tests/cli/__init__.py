"""The command line: argument parsing, the terminal bar, bad input at every stage."""
