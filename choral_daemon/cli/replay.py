"""``choral replay FILE.mcap``: serve a mission recording to Foxglove without the daemon."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import TextIO

from adapters.argtypes import positive

LAYOUT = Path(__file__).resolve().parents[2] / "config" / "foxglove-layout.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "file",
        type=Path,
        metavar="FILE.mcap",
        help="a recording (choral demo --record, or the daemon's recordings directory)",
    )
    parser.add_argument(
        "--port", type=int, default=8765, help="WebSocket port (default: 8765; 0: any free one)"
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1)")
    parser.add_argument("--speed", type=positive, default=1.0, help="times the recorded pace (default: 1)")
    parser.add_argument("--loop", action="store_true", help="start again at the end")
    parser.add_argument("--once", action="store_true", help="exit once the recording has been played")


def run(args: argparse.Namespace, out: TextIO | None = None) -> int:
    """Carry out ``choral replay``; returns the exit status."""
    from ..view.replay import Player, Recording, RecordingError

    out = out or sys.stdout
    try:
        recording = Recording.open(args.file)
    except RecordingError as e:
        print(f"choral replay: error: {e}", file=sys.stderr)
        return 2
    player = Player(recording, args.host, args.port, speed=args.speed)
    try:
        player.start()
    except Exception as e:  # the port is taken, the host is not this machine's
        print(f"choral replay: error: cannot listen on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 2
    seconds = (recording.end_ns - recording.start_ns) / 1e9
    whole = "" if recording.complete else ", cut short: played up to its last complete chunk"
    host = f"[{args.host}]" if ":" in args.host else args.host
    print(
        f"{args.file}: {recording.messages} messages on {len(recording.counts)} topics "
        f"over {seconds:.1f} s{whole}\n"
        f"open ws://{host}:{player.port} in Foxglove (Open connection > Foxglove WebSocket), "
        f"layout {LAYOUT}; playback starts when the first panel subscribes",
        file=out,
        flush=True,
    )

    def on_signal(signum: int, frame: FrameType | None) -> None:
        player.stop()

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, on_signal)
    try:
        player.run(until_end=args.once, loop=args.loop)
    finally:
        player.stop()
    return 0
