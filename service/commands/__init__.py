"""Subcommands of the ``facestream`` console command, one module each."""
