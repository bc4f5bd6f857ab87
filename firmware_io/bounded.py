"""Reading JSON, JSON5 and TOML that anyone may have written, within bounds.

Python's parsers recurse once per level of nesting: a message of 100,000 opening brackets
ends in a RecursionError (a traceback, or a process that dies), and Zenoh's own JSON5
reader is no better. So the size and the nesting depth are checked before anything
parses: strings and comments are blanked out first (a bracket inside them does not
nest), then the brackets are counted. The depth this finds is never below the parser's,
so what passes parses within the limit.
"""
from __future__ import annotations

import json
import re
import sys
from itertools import accumulate

if sys.version_info >= (3, 11):
    import tomllib
else:  # JetPack's Python 3.10
    import tomli as tomllib

MAX_DEPTH = 64  # no file or message of this project nests deeper than about 6

# Strings and comments, per syntax. An unterminated one runs to the end of the input (or of
# its line, where the syntax ends it there), as the parser reads it. Each loop's alternatives
# start with different characters and its tail matches wherever the loop stops (a lone
# backslash at the very end included), so nothing backtracks: each quote is scanned once and
# the blanking takes linear time on any input, without Python 3.11's possessive quantifiers
# (JetPack's Python is 3.10).
_BLANKED = {
    "json": re.compile(r'"(?:[^"\\]|\\.)*(?:"|\\?\Z)', re.DOTALL),
    "json5": re.compile(r'"(?:[^"\\]|\\.)*(?:"|\\?\Z)|\'(?:[^\'\\]|\\.)*(?:\'|\\?\Z)|//[^\n]*|/\*.*?(?:\*/|\Z)', re.DOTALL),
    "toml": re.compile(r'"""(?:[^\\]|\\.)*?(?:"""|\\?\Z)|\'\'\'.*?(?:\'\'\'|\Z)|"(?:[^"\\\n]|\\.)*(?:"|\n|\\?\Z)'
                       r"|'[^'\n]*(?:'|\n|\Z)|#[^\n]*", re.DOTALL),
}
_DEPTH_STEP = {ord("["): 1, ord("{"): 1, ord("]"): -1, ord("}"): -1}


class BoundsError(ValueError):
    """Input larger or more deeply nested than the limit for it."""


def nesting_depth(text: str, syntax: str) -> int:
    """How deeply brackets and braces nest in ``text`` outside its strings and comments."""
    bare = _BLANKED[syntax].sub("", text)
    steps = [_DEPTH_STEP[c] for c in bare.encode("utf-8", "surrogatepass") if c in _DEPTH_STEP]
    return max(accumulate(steps), default=0)


def check_bounds(text: str, what: str, max_bytes: int, syntax: str, max_depth: int = MAX_DEPTH) -> None:
    """BoundsError naming ``what`` if ``text`` is over ``max_bytes`` or nests deeper than ``max_depth``."""
    size = len(text.encode("utf-8", "surrogatepass"))
    if size > max_bytes:
        raise BoundsError(f"{what} is {size:,} bytes, over the limit of {max_bytes:,}")
    depth = nesting_depth(text, syntax)
    if depth > max_depth:
        raise BoundsError(f"{what} nests {depth} levels deep, over the limit of {max_depth}")


def loads_json(data: bytes | str, what: str, max_bytes: int, max_depth: int = MAX_DEPTH):
    """``json.loads`` after ``check_bounds``; BoundsError, UnicodeDecodeError or json.JSONDecodeError."""
    if isinstance(data, bytes):
        if len(data) > max_bytes:
            raise BoundsError(f"{what} is {len(data):,} bytes, over the limit of {max_bytes:,}")
        data = data.decode("utf-8")
    check_bounds(data, what, max_bytes, "json", max_depth)
    return json.loads(data)


def loads_toml(text: str, what: str, max_bytes: int, max_depth: int = MAX_DEPTH) -> dict:
    """``tomllib.loads`` after ``check_bounds``; BoundsError or tomllib.TOMLDecodeError."""
    check_bounds(text, what, max_bytes, "toml", max_depth)
    return tomllib.loads(text)
