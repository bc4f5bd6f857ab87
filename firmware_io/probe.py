"""What a device on a port streams, heard for a moment: the samples it gives, its rate by its
own clock, the packets that give none. ``neurit-edge check --device`` asks this before ``run``."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from firmware_io.decoder import StreamDecoder
from firmware_io.link import SerialLink
from firmware_io.protocol import packet_name, unread_packets


@dataclass
class StreamProbe:
    port: str
    seconds: float
    bytes_in: int
    frames: int
    samples: np.ndarray = field(repr=False)  # what was heard, for the checks run makes of its stream
    rejected_tags: dict[int, int] = field(default_factory=dict)  # frames that gave no sample, by first tag

    @property
    def rate_hz(self) -> float | None:
        """The rate by the device's clock."""
        t_s = self.samples["t_s"][np.isfinite(self.samples["t_s"])]
        return (len(t_s) - 1) / float(t_s[-1] - t_s[0]) if len(t_s) > 2 and t_s[-1] > t_s[0] else None

    def problem(self) -> str | None:
        """Why ``run`` would not track from this stream, in one line naming the fix; None if it would."""
        if len(self.samples):
            return None
        where = f"serial {self.port}"
        if not self.bytes_in:
            return (f"{where}: nothing arrived in {self.seconds:g} s: is the device powered and its output on? "
                    f"(`neurit-ch110 configure --port {self.port}` turns it on)")
        if self.rejected_tags:
            return f"{where}: {unread_packets(self.rejected_tags, self.port)}"
        return f"{where}: {self.bytes_in} bytes in {self.seconds:g} s but no valid frame: check serial.baud against the device's"

    def as_dict(self) -> dict:
        rate = self.rate_hz
        return {"port": self.port, "seconds": self.seconds, "bytes": self.bytes_in, "frames": self.frames,
                "samples": len(self.samples), "rate_hz": None if rate is None else round(rate, 1),
                "rejected_packets": {packet_name(t): n for t, n in sorted(self.rejected_tags.items())}}


def probe_stream(link: SerialLink, seconds: float = 2.0, first: bytes = b"") -> StreamProbe:
    """Listen on the open ``link`` for ``seconds`` (``first``: bytes already read from it)."""
    decoder = StreamDecoder()
    parts = [decoder.feed(first)]
    received = len(first)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        chunk = link.read()
        received += len(chunk)
        parts.append(decoder.feed(chunk))
    return StreamProbe(link.path, seconds, received, decoder.stats.frames, np.concatenate(parts),
                       dict(decoder.stats.rejected_tags))
