"""The mission seen from outside: a live Foxglove view and an MCAP recording of every mission.

:class:`MissionFeed` reads the daemon (its journal records, its robots' updates, the current
mission's state) and turns it into Foxglove messages on its own thread (:mod:`.channels`
says which); :class:`LiveView` serves them over the Foxglove WebSocket protocol and
:class:`Recorder` writes them to MCAP files. :func:`view_services` builds the three from the
daemon's ``[view]`` table.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .feed import MissionFeed as MissionFeed
from .feed import MissionInfo as MissionInfo
from .feed import Translator as Translator
from .recorder import Recorder as Recorder
from .server import LiveView as LiveView

if TYPE_CHECKING:
    from ..daemon import Daemon
    from ..service import Service

MB = 1024 * 1024


def view_services(daemon: Daemon) -> list[Service]:
    """The feed, then the live view and the recorder the daemon's ``[view]`` table asks for."""
    settings = daemon.config.view
    feed = MissionFeed(daemon)
    services: list[Service] = [feed]
    address = settings.address
    if address is not None:
        services.append(LiveView(feed, *address))
    if settings.record:

        def on_file(path: object) -> None:
            daemon.recording = None if path is None else str(path)

        services.append(
            Recorder(
                feed,
                daemon.config.recordings,
                max_file_bytes=int(settings.record_max_file_mb * MB),
                max_total_bytes=int(settings.record_max_total_mb * MB),
                flush_s=settings.record_flush_s,
                on_file=on_file,
            )
        )
    return services
