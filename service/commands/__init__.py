"""Subcommands of the ``facestream`` console command, one module each.

The modules whose names start with an underscore are shared by the
commands: ``_conventions`` (exit codes, one-line errors, plain-text help,
progress bars) and ``_loader_options`` (the options that load sentence files).
"""
