"""One logging setup for every command line of the project: time, logger, level, message,
on stderr (stdout stays for what a command prints as its result)."""
from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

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


def exit_status(action: Callable[[], object], errors: dict[type[Exception], int], log: logging.Logger) -> int:
    """Run a command's ``action``: 0 when it returns; when it raises one of ``errors``' kinds
    (the first that matches), that error as one line on ``log`` and its exit status."""
    try:
        action()
    except tuple(errors) as exc:
        log.error("%s", exc)
        return next(status for kind, status in errors.items() if isinstance(exc, kind))
    return 0
