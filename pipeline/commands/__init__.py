"""Subcommands of the ``d2hc`` console script, one module each.

Each module defines ``register(subparsers)`` that adds its parser and sets ``func`` (a callable
taking the parsed namespace and returning an exit status).
"""
