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


EXIT_OUT_OF_MEMORY = 2  # as every other limit a command cannot start under


def run_command(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> int:
    """A command line with subcommands: parse, set up logging (``--verbose`` where it has
    one), and run the subcommand's ``func``; its return is the exit status. Out of memory,
    at start or later, is one line naming the limit and exit 2, not a traceback."""
    args = parser.parse_args(argv)
    setup_logging(getattr(args, "verbose", False))
    try:
        return args.func(args)
    except MemoryError as exc:
        return _out_of_memory(f"an allocation failed{f' ({exc})' if str(exc) else ''}")
    except ImportError as exc:  # a library the loader could not map: no address space left
        if "failed to map segment" not in str(exc) and "cannot allocate memory" not in str(exc).lower():
            raise
        return _out_of_memory(f"loading {getattr(exc, 'name', None) or 'a library'} failed ({str(exc).splitlines()[0][-120:]})")


def _out_of_memory(what: str) -> int:
    logging.getLogger("neurit").error("out of memory: %s; raise the process's limit (systemd: MemoryMax= or LimitAS=, "
                                      "a shell: ulimit -v) or free memory", what)
    return EXIT_OUT_OF_MEMORY


def exit_status(action: Callable[[], object], errors: dict[type[Exception], int], log: logging.Logger) -> int:
    """Run a command's ``action``: 0 when it returns; when it raises one of ``errors``' kinds
    (the first that matches), that error as one line on ``log`` and its exit status."""
    try:
        action()
    except tuple(errors) as exc:
        log.error("%s", exc)
        return next(status for kind, status in errors.items() if isinstance(exc, kind))
    return 0
