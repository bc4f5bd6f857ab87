"""The Foxglove WebSocket protocol under both of its names.

Foxglove's protocol was ``foxglove.websocket.v1``; ``foxglove-sdk`` serves it as
``foxglove.sdk.v1`` only and refuses a client that offers the old name alone (HTTP 400), which
older Foxglove apps and the ROS foxglove_bridge's clients do. The messages are the same, so
``SubprotocolFront`` listens where the user asked, accepts either name, and relays each
client's frames to the SDK's server on loopback, and its frames back, unchanged.
"""
from __future__ import annotations

import logging
import threading

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
from websockets.sync.server import ServerConnection, serve

log = logging.getLogger(__name__)

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
SUBPROTOCOLS = (SDK_SUBPROTOCOL, "foxglove.websocket.v1")  # the first a client offers wins


class SubprotocolFront:
    """A WebSocket server on ``host:port`` (0: any free port) in front of the SDK's server on
    127.0.0.1:``upstream_port``, a pair of relay threads per client."""

    def __init__(self, host: str, port: int, upstream_port: int) -> None:
        self.upstream = f"ws://127.0.0.1:{upstream_port}"
        self._server = serve(self._relay, host, port, subprotocols=list(SUBPROTOCOLS), compression=None, max_size=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, name="foxglove-front", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._server.shutdown()
        self._thread.join(5)

    def _relay(self, client: ServerConnection) -> None:
        try:
            upstream = connect(self.upstream, subprotocols=[SDK_SUBPROTOCOL], compression=None, max_size=None, open_timeout=5)
        except (OSError, TimeoutError, ConnectionClosed) as exc:
            log.warning("Foxglove: the view's server did not take a client: %s", exc)
            client.close(1011, "the view's server is not answering")
            return
        with upstream:
            back = threading.Thread(target=_pipe, args=(upstream, client), name="foxglove-back", daemon=True)
            back.start()
            _pipe(client, upstream)
            back.join(5)


def _pipe(source, sink) -> None:
    """Every frame from ``source`` to ``sink`` until either closes; then both are closed."""
    try:
        for frame in source:
            sink.send(frame)
    except ConnectionClosed:
        pass
    finally:
        source.close()
        sink.close()
