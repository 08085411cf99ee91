"""The command-line layer: the `cellsync` command and its views (gateway.cli.main)."""
