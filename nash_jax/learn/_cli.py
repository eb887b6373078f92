"""`nash-jax train` and `nash-jax evaluate` (registered by `nash_jax.cli`)."""


def register(sub) -> None:
    """Add this module's subcommands to the `nash-jax` parser's `sub` (subparsers)."""
