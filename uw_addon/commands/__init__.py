"""One module per CLI sub-command (see ``uw_addon/cli.py`` for the contract)."""
