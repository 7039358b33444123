"""Command-line interface: `formation-mpc SUBCOMMAND ...`."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `formation-mpc` console script; returns the exit code."""
    del argv
    print("formation-mpc: no subcommands yet", file=sys.stderr)
    return 2
