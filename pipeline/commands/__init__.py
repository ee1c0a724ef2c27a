"""Subcommands of the ``d2hc`` console script, one module each.

Each module defines ``register(subparsers)`` that adds its parser and sets ``func`` (a callable
taking the parsed namespace and returning an exit status). The dispatcher (``pipeline.cli``)
imports only the module of the command it runs: a module imports what only its run needs
(torch, Dask, the stages) inside ``run``.
"""

from __future__ import annotations

import argparse


def positive_int(flag: str):
    """argparse type: an integer >= 1 for ``flag``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} expects a whole number, got {text!r}")
        if value < 1:
            raise argparse.ArgumentTypeError(
                f"{flag} must be >= 1, got {value} (leave {flag} out to size it to the machine)")
        return value
    return parse
