"""Pre-built CDR layouts: a message serialised once, its numbers written in place after.

A message whose strings and sequence lengths are fixed (frame ids set at start, one
transform per ``TFMessage``) has the same CDR bytes every time but for its numbers, at the
same offsets. ``CdrLayout`` finds those offsets once, by serialising the message through
the general serialiser with a distinct sentinel in each number it takes, and then writes a
message as a copy of those bytes with the numbers packed into place: no message objects
and no serialiser per message, a few microseconds where the 50 Hz odometry and the IMU's
200 Hz used to spend tens (and several times that on a core that slept in between).

Nothing here knows a ROS type: the caller's ``build`` makes the bytes from the numbers, as
the general path does, so both give the same bytes by construction, and the tests hold
them to it.
"""
from __future__ import annotations

import operator
import struct
from collections.abc import Callable, Sequence

# The struct codes a layout's numbers may have: CDR's little-endian int32, uint32 and float64.
SIZES = {"i": 4, "I": 4, "d": 8}


class LayoutError(ValueError):
    """The message's bytes do not hold its numbers at offsets of their own."""


def _sentinels(kinds: str, seed: int) -> list[float | int]:
    """A distinct value for each number, unlike any a message carries: doubles of odd
    exponents and mantissas, integers above any timestamp's seconds or nanoseconds."""
    values: list[float | int] = []
    for i, kind in enumerate(kinds):
        if kind == "d":
            values.append(-(1.0 + (7 * i + 3 + 1000 * seed) / 2**20) * 2.0**-777)
        elif kind == "i":
            values.append(0x5A3C0000 + 97 * i + 7919 * seed)
        else:
            values.append(0xC3A50000 + 89 * i + 6007 * seed)
    return values


def _occurrences(data: bytes, pattern: bytes) -> list[int]:
    found, start = [], data.find(pattern)
    while start >= 0:
        found.append(start)
        start = data.find(pattern, start + 1)
    return found


class CdrLayout:
    """``build(*numbers) -> bytes`` for numbers of struct ``kinds`` ('i', 'I', 'd'), laid out
    once; ``pack(numbers)`` then gives what ``build`` would, much faster. A number may sit
    at several offsets (a variance on two diagonal entries). Raises ``LayoutError`` when a
    number is not found, or lands elsewhere with other values (the layout depends on it)."""

    def __init__(self, build: Callable[..., bytes], kinds: str) -> None:
        if set(kinds) - SIZES.keys():
            raise LayoutError(f"kinds {kinds!r}: expected only {''.join(SIZES)}")
        self.kinds = kinds
        places = self._locate(build, 0)
        if self._locate(build, 1) != places:
            raise LayoutError("the numbers moved when their values changed: the message's layout depends on them")
        self.template = build(*_sentinels(kinds, 0))
        # (offset, argument) in the order they appear; consecutive ones become one struct.
        occupied = sorted((offset, arg) for arg, offsets in enumerate(places) for offset in offsets)
        self._runs: list[tuple[int, struct.Struct, Callable]] = []
        start = 0
        for i in range(1, len(occupied) + 1):
            if i == len(occupied) or occupied[i][0] != occupied[i - 1][0] + SIZES[kinds[occupied[i - 1][1]]]:
                run = occupied[start:i]
                args = [arg for _, arg in run]
                fmt = "<" + "".join(kinds[arg] for arg in args)
                pick = operator.itemgetter(*args) if len(args) > 1 else (lambda values, a=args[0]: (values[a],))
                self._runs.append((run[0][0], struct.Struct(fmt), pick))
                start = i

    def _locate(self, build: Callable[..., bytes], seed: int) -> list[list[int]]:
        values = _sentinels(self.kinds, seed)
        data = build(*values)
        places, taken = [], set()
        for i, (kind, value) in enumerate(zip(self.kinds, values)):
            offsets = _occurrences(data, struct.pack("<" + kind, value))
            if not offsets:
                raise LayoutError(f"number {i} ({kind}) is not in the message's bytes")
            span = {o + k for o in offsets for k in range(SIZES[kind])}
            if span & taken:
                raise LayoutError(f"number {i} ({kind}) overlaps another in the message's bytes")
            taken |= span
            places.append(offsets)
        return places

    def pack(self, numbers: Sequence[float | int]) -> bytes:
        """The message's bytes with these numbers (as many as ``kinds``, in its order)."""
        buffer = bytearray(self.template)
        for offset, layout, pick in self._runs:
            layout.pack_into(buffer, offset, *pick(numbers))
        return bytes(buffer)
