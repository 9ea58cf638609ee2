"""teleop subcommands beyond `run`; importing this package registers them."""
