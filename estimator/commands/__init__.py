"""Subcommands of the `estimator` CLI beyond `serve` and `list`, one module per verb.

Each module calls `estimator.cli.register_command(name, add_args, run, help)` at import time;
`estimator.cli.main` imports every module here before it parses the command line.
"""
