"""teleop subcommands beyond `run`; importing this package registers them."""

from teleop.commands import study  # noqa: E402,F401
