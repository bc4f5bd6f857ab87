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
    bytes_in: int = 0
    frames: int = 0
    samples: int = 0
    rate_hz: float | None = None  # by the device's clock
    rejected_packets: dict[str, int] = field(default_factory=dict)  # frames that gave no sample, by packet
    rejected_tags: tuple[int, ...] = ()
    samples_heard: np.ndarray | None = field(default=None, repr=False)  # for the checks run makes of its stream

    def problem(self) -> str | None:
        """Why ``run`` would not track from this stream, in one line naming the fix; None if it would."""
        if self.samples:
            return None
        where = f"serial {self.port}"
        if not self.bytes_in:
            return (f"{where}: nothing arrived in {self.seconds:g} s: is the device powered and its output on? "
                    f"(`neurit-ch110 configure --port {self.port}` turns it on)")
        if self.rejected_tags:
            return f"{where}: {unread_packets(self.rejected_tags, self.port)}"
        return f"{where}: {self.bytes_in} bytes in {self.seconds:g} s but no valid frame: check serial.baud against the device's"

    def as_dict(self) -> dict:
        return {"port": self.port, "seconds": self.seconds, "bytes": self.bytes_in, "frames": self.frames, "samples": self.samples,
                "rate_hz": None if self.rate_hz is None else round(self.rate_hz, 1), "rejected_packets": self.rejected_packets}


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
    samples = np.concatenate(parts)
    t_s = samples["t_s"][np.isfinite(samples["t_s"])]
    rate = (len(t_s) - 1) / float(t_s[-1] - t_s[0]) if len(t_s) > 2 and t_s[-1] > t_s[0] else None
    tags = decoder.stats.rejected_tags
    return StreamProbe(link.path, seconds, received, decoder.stats.frames, len(samples), rate,
                       {packet_name(t): n for t, n in sorted(tags.items())}, tuple(sorted(tags)), samples)
