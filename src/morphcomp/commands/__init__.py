"""One module per ``morphcomp`` subcommand, each with ``register(subparsers)``."""
