"""One logging setup for every command line of the project: time, logger, level, message,
on stderr (stdout stays for what a command prints as its result)."""
from __future__ import annotations

import logging
import sys

FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


def setup_logging(verbose: bool = False) -> None:
    """INFO and above, DEBUG too when ``verbose``; the first call in a process decides."""
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format=FORMAT, stream=sys.stderr)
