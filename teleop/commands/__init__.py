"""teleop subcommands beyond `run`; importing this package registers them."""

from teleop.commands import record, study  # noqa: E402,F401
