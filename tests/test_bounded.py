"""Untrusted JSON, JSON5 and TOML: size and nesting checked before any parser recurses."""
from __future__ import annotations

import json

import pytest

from firmware_io.bounded import BoundsError, check_bounds, loads_json, loads_toml, nesting_depth


@pytest.mark.parametrize("syntax,text,depth", [
    ("json", '{"a": [1, {"b": "]]]["}]}', 3),
    ("json", '{"a": "\\"[[[\\"", "b": [[]]}', 3),  # escaped quotes stay inside the string
    ("json", '"a\\\\"[["', 2),  # an escaped backslash ends the string; then an unterminated one
    ("json", '[[ "' + "[" * 1000, 2),  # an unterminated string runs to the end, as the parser reads it
    ("json5", "{a: '[[', // [[[\n /* [[ */ b: [1]}", 2),
    ("toml", 'a = [[1], {b = "]]"}]  # [[[[\n', 2),
    ("toml", "c = '''[[[\n'''\n[t]\nx = \"\"\"{{\n\"\"\"\ny = 'x[['\n", 1),  # a table header is one level
    ("toml", "a = '" + "[" * 50 + "\nb = [1]\n", 1),  # a literal string ends at its line
])
def test_brackets_inside_strings_and_comments_do_not_nest(syntax, text, depth):
    assert nesting_depth(text, syntax) == depth


def test_what_passes_parses_and_the_depth_is_never_below_the_parsers():
    nested = json.dumps({"a": [[{"b": [1, "]}"]}]]})
    assert nesting_depth(nested, "json") == 5
    assert loads_json(nested, "m", 1000, max_depth=5) == json.loads(nested)
    with pytest.raises(BoundsError, match="m nests 5 levels deep, over the limit of 4"):
        loads_json(nested, "m", 1000, max_depth=4)
    assert loads_toml('a = [[1, "]"], {b = [2]}]\n', "cfg", 1000) == {"a": [[1, "]"], {"b": [2]}]}


def test_too_deep_or_too_large_is_a_bounds_error_naming_the_input():
    with pytest.raises(BoundsError, match="the message nests 100000 levels deep, over the limit of 64"):
        loads_json(b"[" * 100000 + b"]" * 100000, "the message", 1 << 20)
    with pytest.raises(BoundsError, match="edge.toml nests 5000 levels deep"):
        loads_toml("a = " + "[" * 5000 + "]" * 5000, "edge.toml", 1 << 20)
    with pytest.raises(BoundsError, match="the message is 2,001 bytes, over the limit of 2,000"):
        loads_json(b" " * 2001, "the message", 2000)
    with pytest.raises(BoundsError, match="over the limit of 10"):
        check_bounds("é" * 6, "text", 10, "json")  # bytes, not characters
    with pytest.raises(UnicodeDecodeError):
        loads_json(b"\xff", "m", 10)
