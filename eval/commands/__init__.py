"""One module per ``vmnbench`` subcommand: ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args, config) -> exit status`` (``eval/cli.py`` wires them up)."""
from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """An argparse type for counts (workers, threads, batch sizes): an integer of at least 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1, got {value}")
    return value
