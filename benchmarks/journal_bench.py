"""What a journaled fact costs: the synced SQLite write, the fold, and replaying a long journal.

For each ``synchronous`` setting (FULL, the daemon's, against NORMAL, which survives a killed
process but not a power cut) it appends ``--events`` robot reports, one transaction each as the
runner writes them, to a fresh journal in ``--dir`` (default: a temporary directory; point it
at the state directory's disk to measure that disk), and prints the median and 95th percentile
of one append. Then the fold: the median time of ``apply`` for a report, and the time to replay
the whole journal (decode and fold every fact) as a restart does.

    python -m benchmarks.journal_bench [--events 2000] [--dir DIR]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.machine import machine_line
from choral_daemon.journal import Journal
from choral_daemon.mission import apply, replay
from choral_daemon.mission import events as ev


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def append_times(path: Path, n: int, synchronous: str) -> list[float]:
    journal = Journal(path)
    journal.open()
    journal.db.execute(f"PRAGMA synchronous={synchronous}")
    mission = journal.create_mission("bench", {}, "IDLE")
    journal.append(mission, 0.0, ("started", ev.encode(ev.Started(0.0, ("a", "b", "c")))))
    out = []
    for i in range(n):
        fact = ev.Reported(float(i), "abc"[i % 3], i * 0.1, 2.0, 1.0 - i * 1e-5)
        t0 = time.perf_counter()
        journal.append(mission, fact.at_s, (fact.kind, ev.encode(fact)))
        out.append(time.perf_counter() - t0)
    journal.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--events", type=int, default=2000)
    parser.add_argument(
        "--dir", type=Path, help="where to write the journals (default: a temporary directory)"
    )
    args = parser.parse_args(argv)
    print(machine_line())
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        rows = []
        for mode in ("FULL", "NORMAL"):
            times = append_times(Path(tmp) / f"{mode}.sqlite3", args.events, mode)
            rows.append((mode, statistics.median(times) * 1e6, _percentile(times, 0.95) * 1e6))
        full, normal = rows[0][1], rows[1][1]
        print(f"\nappend one fact ({args.events} appends, {Path(tmp)})")
        print("| synchronous | median us | p95 us |")
        print("|-------------|----------:|-------:|")
        for mode, med, p95 in rows:
            print(f"| {mode:<11} | {med:9.0f} | {p95:6.0f} |")
        print(f"FULL / NORMAL median: {full / normal:.2f}")

        journal = Journal(Path(tmp) / "FULL.sqlite3")
        journal.open()
        records = journal.events(1, facts_only=True)
        t0 = time.perf_counter()
        facts = [ev.decode(r.type, r.at_s, r.data) for r in records]
        state = replay(facts)
        replay_s = time.perf_counter() - t0
        journal.close()
        folds = []
        for fact in facts[1:200]:
            t0 = time.perf_counter()
            apply(state, fact)
            folds.append(time.perf_counter() - t0)
        print(f"\nfold one report: median {statistics.median(folds) * 1e6:.0f} us")
        print(f"replay {len(facts)} facts (decode + fold): {replay_s * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
