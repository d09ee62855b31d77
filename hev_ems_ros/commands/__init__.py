"""Subcommands of ``hev-ems``: one module each, with ``register(subparsers)``."""
