"""Subcommands of the ``flexinv`` command line; each module has ``register(subparsers)``."""
