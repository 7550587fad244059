"""``choral daemon``: run the daemon in the foreground, the way systemd starts it.

Logs are JSON lines on stdout (journald keeps them). The supervisor starts the daemon (journal,
planner, fleet, mission), then the view (the live Foxglove server and the mission recorder),
then the command socket, then the watchdog, and stops them in reverse order. SIGTERM or
SIGINT stops everything cleanly (STOPPING=1 first) and exits 0; a crashed service stops
everything and exits 1; an invalid config file exits 2 before anything starts.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Literal, TextIO

import structlog

from ..notify import Notifier, Watchdog, watchdog_interval_s

if TYPE_CHECKING:
    from ..config import DaemonConfig
    from ..daemon import Daemon

log = structlog.get_logger("choral.run")

LEVELS = ("debug", "info", "warning", "error")
#: Exit statuses: stopped by a signal; a service crashed; an invalid config file; refused to
#: start on its state (a damaged journal, a state directory or socket another daemon holds),
#: which a restart would not change (the unit's RestartPreventExitStatus).
CLEAN, CRASHED, CONFIG_ERROR, REFUSED_TO_START = 0, 1, 2, 3

_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
#: Stop signals that arrived before the event loop took them over (see install_early_handlers).
_early_signals: list[signal.Signals] = []
_before: dict[signal.Signals, object] = {}


def _early_handler(signum: int, frame: object) -> None:
    _early_signals.append(signal.Signals(signum))


def install_early_handlers() -> dict[signal.Signals, object]:
    """Catch SIGTERM and SIGINT from now on, before anything starts and after the loop stops.

    Until the event loop's handlers take over (and once they are gone again, while the
    daemon tears down), a stop signal is only noted: one that came before start-up makes
    :func:`serve` stop at once and exit 0, and a second SIGTERM during teardown is harmless
    (the default action would kill the daemon with -15 half-way through its stop).
    """
    before = {sig: signal.signal(sig, _early_handler) for sig in _STOP_SIGNALS}
    if not _before:  # what was there before this module's first handler, to restore on a config error
        _before.update({sig: h for sig, h in before.items() if h is not _early_handler})
    return dict(_before)


#: The root handler :func:`configure_logging` installs (and replaces when called again).
HANDLER_NAME = "choral"

#: Run on every line, structlog's and the stdlib's alike, before it is rendered.
_SHARED_PROCESSORS: tuple[structlog.typing.Processor, ...] = (
    structlog.contextvars.merge_contextvars,
    structlog.stdlib.add_log_level,
    structlog.stdlib.add_logger_name,
    structlog.processors.TimeStamper(fmt="iso", utc=True),
)


class _StandardStream:
    """``sys.stdout`` or ``sys.stderr`` as it is when a line is written (tests swap them)."""

    def __init__(self, name: Literal["stdout", "stderr"]) -> None:
        self.name = name

    def write(self, text: str) -> int:
        stream: TextIO = getattr(sys, self.name)
        return stream.write(text)

    def flush(self) -> None:
        stream: TextIO = getattr(sys, self.name)
        stream.flush()


def configure_logging(level: str = "info", stream: TextIO | Literal["stdout", "stderr"] = "stdout") -> None:
    """Every log line of the process as one JSON object on ``stream``: structlog's and the stdlib's.

    structlog goes through stdlib logging (an event becomes a record of the stdlib logger of
    the same name), and one root handler renders every record with the same processors,
    whether it came from the daemon's structlog calls (key-value pairs) or from an adapter's
    ``logging`` call (%-style arguments, ``extra`` fields): ``event``, ``level``, ``logger``,
    ``timestamp``, the fields, and tracebacks as structured ``exception`` lists. ``level``
    is the root logger's (and the handler's), so it filters both kinds. ``"stdout"`` and
    ``"stderr"`` mean the standard stream current at each line. Calling this again replaces
    the handler it installed before instead of adding a second one.
    """
    threshold = logging.getLevelNamesMapping()[level.upper()]
    structlog.configure(
        processors=[
            structlog.stdlib.filter_by_level,
            *_SHARED_PROCESSORS,
            structlog.stdlib.PositionalArgumentsFormatter(),
            structlog.stdlib.ProcessorFormatter.wrap_for_formatter,
        ],
        wrapper_class=structlog.stdlib.BoundLogger,
        logger_factory=structlog.stdlib.LoggerFactory(),
        cache_logger_on_first_use=False,
    )
    handler = logging.StreamHandler(_StandardStream(stream) if isinstance(stream, str) else stream)
    handler.set_name(HANDLER_NAME)
    handler.setLevel(threshold)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=[*_SHARED_PROCESSORS, structlog.stdlib.ExtraAdder()],
            processors=[
                structlog.stdlib.ProcessorFormatter.remove_processors_meta,
                structlog.processors.dict_tracebacks,
                structlog.processors.JSONRenderer(),
            ],
        )
    )
    root = logging.getLogger()
    remove_logging_handler()
    root.addHandler(handler)
    root.setLevel(threshold)


def remove_logging_handler() -> None:
    """Take away the root handler :func:`configure_logging` installed, if any (tests call this)."""
    root = logging.getLogger()
    for h in [h for h in root.handlers if h.get_name() == HANDLER_NAME]:
        root.removeHandler(h)
        h.close()


def with_overrides(
    config: DaemonConfig,
    *,
    socket: Path | None = None,
    state_dir: Path | None = None,
    group: str | None = None,
) -> DaemonConfig:
    """The config with command-line overrides applied (relative paths against the current directory)."""
    return dataclasses.replace(
        config,
        socket=config.socket if socket is None else socket.absolute(),
        state_dir=config.state_dir if state_dir is None else state_dir.absolute(),
        group=config.group if group is None else group,
    )


def status_text(daemon: Daemon) -> str:
    mission = daemon.mission
    if mission is None:
        return "idle: no mission submitted"
    return f"mission {mission.spec.name!r}: {mission.phase.value}"


async def serve(config: DaemonConfig, *, notifier: Notifier | None = None) -> int:
    """Run until SIGTERM/SIGINT (returns 0) or until a service crashes (returns 1)."""
    from ..control import ControlError, ControlServer
    from ..daemon import Daemon
    from ..journal import JournalError
    from ..locks import LockError
    from ..service import Supervisor
    from ..view import view_services

    notifier = notifier or Notifier.from_env()
    daemon = Daemon(config)
    control = ControlServer(daemon, config.socket, group=config.group)
    watchdog = Watchdog(notifier, interval_s=watchdog_interval_s(), status=lambda: status_text(daemon))
    supervisor = Supervisor([daemon, *view_services(daemon), control, watchdog])

    loop = asyncio.get_running_loop()
    stop = asyncio.Event()

    def on_signal(sig: signal.Signals) -> None:
        if stop.is_set():
            log.info("signal_ignored_already_stopping", signal=sig.name)
            return
        log.info("signal_received", signal=sig.name)
        stop.set()

    signals = _STOP_SIGNALS
    for sig in signals:
        loop.add_signal_handler(sig, on_signal, sig)
    code = CLEAN
    try:
        if _early_signals:  # stopped before anything started
            log.info("signal_received", signal=_early_signals[0].name, before="start")
            notifier.stopping(status="stopped before start")
            return CLEAN
        try:
            # A signal during start-up is acted on once start-up is done: cancelling a
            # service half-way through its on_start would leave what it opened behind.
            await supervisor.start()
        except (JournalError, LockError, ControlError) as e:
            log.error("daemon_start_refused", error=str(e))
            print(f"choral daemon: error: {e}", file=sys.stderr)
            return REFUSED_TO_START
        except Exception as e:
            log.error("daemon_start_failed", error=str(e))
            print(f"choral daemon: error: {e}", file=sys.stderr)
            return CRASHED
        log.info(
            "daemon_ready", socket=str(config.socket), state_dir=str(config.state_dir), source=config.source
        )
        notifier.ready(status=f"listening on {config.socket}; {status_text(daemon)}")
        crashed = asyncio.ensure_future(supervisor.wait_any_crashed())
        stopping = asyncio.ensure_future(stop.wait())
        try:
            await asyncio.wait({crashed, stopping}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for f in (crashed, stopping):
                f.cancel()
            await asyncio.gather(crashed, stopping, return_exceptions=True)
        if crashed.done() and not crashed.cancelled():
            service, exc = crashed.result()
            log.error("daemon_crashed", service=service.name, error=repr(exc))
            code = CRASHED
        notifier.stopping(status="stopping" if code == CLEAN else "stopping after a crash")
        await supervisor.stop()
        log.info("daemon_stopped", exit_code=code)
        return code
    finally:
        await supervisor.stop()  # a no-op after a clean stop or a failed start
        for sig in signals:
            loop.remove_signal_handler(sig)
        install_early_handlers()  # the rest of the teardown ignores (notes) further signals
        notifier.close()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``choral daemon``."""
    parser.add_argument("--config", type=Path, required=True, help="daemon config file (TOML)")
    parser.add_argument("--socket", type=Path, help="command socket path (overrides daemon.socket)")
    parser.add_argument("--state-dir", type=Path, help="journal directory (overrides daemon.state_dir)")
    parser.add_argument("--group", help="group whose members may use the socket (overrides daemon.group)")
    parser.add_argument("--log-level", choices=LEVELS, default="info", help="default: info")


def run(args: argparse.Namespace) -> int:
    """Carry out ``choral daemon``; returns the exit status."""
    previous = install_early_handlers()  # first: a SIGTERM from here on stops the daemon cleanly
    from ..config import ConfigError, load_daemon_config

    try:
        config = load_daemon_config(args.config)
    except ConfigError as e:
        print(f"choral daemon: error: {e}", file=sys.stderr)
        for sig, handler in previous.items():  # (for a caller in the same process, as tests are)
            signal.signal(sig, handler)  # type: ignore[arg-type]
        return CONFIG_ERROR
    config = with_overrides(config, socket=args.socket, state_dir=args.state_dir, group=args.group)
    configure_logging(args.log_level)
    code = asyncio.run(serve(config))
    # All that is left is the interpreter's exit, which gives signals with a Python handler
    # their default action back before it tears the modules down (0.4-0.6 s with the planning
    # stack): a second SIGTERM then would kill the stopped daemon with -15. Ignored instead.
    for sig in _STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    return code
