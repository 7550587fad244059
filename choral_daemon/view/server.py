"""The live view: the feed's channels served over the Foxglove WebSocket protocol.

``foxglove-sdk`` runs the server on its own threads; each client has a bounded queue there,
so a slow client loses its oldest messages and one that stops reading is dropped, without
the daemon waiting for it. A client that subscribes to a channel showing a state (the map,
the plan, the targets, the robots) is sent that channel's latest message at once. When the
address cannot be bound the daemon goes on without a live view and tries again every
``retry_s`` seconds.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Sequence
from typing import Any

import foxglove
import structlog
from foxglove.websocket import ChannelView, Client, ServerListener

from ..service import Service
from .channels import ChannelSet, record_only
from .feed import Item, MissionFeed, MissionInfo

log = structlog.get_logger("choral.view")


class _Listener(ServerListener):
    """The server's callbacks (on its threads): remember which channels want their latest message."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.wanted: set[str] = set()

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self.lock:
            self.wanted.add(channel.topic)

    def take(self) -> set[str]:
        with self.lock:
            wanted, self.wanted = self.wanted, set()
        return wanted


class LiveView(Service):
    """Serves the feed on ``host:port`` (port 0: any free port; see :attr:`port`)."""

    name = "view-server"

    def __init__(self, feed: MissionFeed, host: str, port: int, *, retry_s: float = 10.0) -> None:
        super().__init__()
        self.feed = feed
        self.host = host
        self.requested_port = port
        self.retry_s = retry_s
        self.server: Any = None
        self._channels = ChannelSet(foxglove.Context())
        self._listener = _Listener()

    @property
    def port(self) -> int | None:
        return None if self.server is None else int(self.server.port)

    @property
    def url(self) -> str | None:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return None if self.port is None else f"ws://{host}:{self.port}"

    async def on_start(self) -> None:
        self.feed.attach(self)
        if not self._listen(first=True):
            self.spawn(self._retry(), "listen")

    async def on_stop(self) -> None:
        self.feed.detach(self)
        server, self.server = self.server, None
        if server is not None:
            server.stop()

    def _listen(self, first: bool = False) -> bool:
        try:
            self.server = foxglove.start_server(
                name="choral",
                host=self.host,
                port=self.requested_port,
                context=self._channels.context,
                server_listener=self._listener,
            )
        except Exception as e:  # the address is taken or not this machine's
            if first:
                log.error(
                    "view_listen_failed",
                    host=self.host,
                    port=self.requested_port,
                    error=str(e),
                    retry_s=self.retry_s,
                )
            return False
        log.info("view_listening", url=self.url)
        return True

    async def _retry(self) -> None:
        while True:
            await asyncio.sleep(self.retry_s)
            if self._listen():
                return

    # -- the outlet (on the view's thread) --------------------------------------------------

    def begin(self, mission: MissionInfo) -> None:
        pass

    def write(self, items: Sequence[Item]) -> None:
        for topic, message, ns in items:
            if not record_only(topic):
                self._channels.log(topic, message, ns)
        self._resend()

    def end(self) -> None:
        pass

    def tick(self, now_ns: int) -> None:
        self._resend()

    def _resend(self) -> None:
        wanted = self._listener.take()
        if not wanted:
            return
        for topic, message, ns in self.feed.latched():
            if topic in wanted:
                self._channels.log(topic, message, ns)
