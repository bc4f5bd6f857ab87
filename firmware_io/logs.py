"""One logging setup for every command line of the project: time, logger, level, message,
on stderr (stdout stays for what a command prints as its result)."""
from __future__ import annotations

import argparse
import logging
import sys

FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def setup_logging(verbose: bool = False) -> None:
    """INFO and above, DEBUG too when ``verbose``; the first call in a process decides."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format=FORMAT, stream=sys.stderr)


def run_command(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """A command line with subcommands: parse, set up logging (``--verbose`` where it has
    one), and run the subcommand's ``func``; its return is the exit status."""
    args = parser.parse_args(argv)
    setup_logging(getattr(args, "verbose", False))
    return args.func(args)
