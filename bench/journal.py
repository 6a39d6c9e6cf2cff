"""What the replay server's insert log costs (replay/journal.py): the insert rate of a real server with
the log on and off, interleaved in one run; the disk bytes per transition; and the time to rebuild D
from a log of 10^6 Hopper-v5 transitions (no snapshot: the worst case). The host's speed is checked
in the same run (a fixed numpy loop before and after), and a run on a slowed host is flagged.

    python -m bench.journal [--count 100000] [--repeat 3] [--recover 1000000]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.replay import SHAPES, Server, insert
from replay.buffer import RingBuffer
from replay.journal import Journal, read, record_size

ENV = "Hopper-v5"


def host_speed() -> float:
    """Seconds for a fixed piece of work (512 x 512 float32 products, one thread's worth): lower is faster."""
    a = np.random.default_rng(0).normal(size=(512, 512)).astype(np.float32)
    t0 = time.perf_counter()
    for _ in range(40):
        a = np.tanh(a @ a * 1e-3)
    return time.perf_counter() - t0


def insert_rates(count: int, repeat: int, folder: Path) -> dict:
    procs: list[subprocess.Popen] = []
    rates: dict[str, list[float]] = {"log on": [], "log off": []}
    disk = []
    for r in range(repeat):
        for mode in ("log on", "log off") if r % 2 == 0 else ("log off", "log on"):
            run_dir = folder / f"{mode.replace(' ', '-')}-{r}"
            extra = ["--run-dir", str(run_dir), *([] if mode == "log on" else ["--no-journal"])]
            server = Server(procs, folder, ENV, capacity=10**6, extra=extra)
            try:
                row = insert(server, procs, folder, ENV, count)
                if mode == "log on":  # before the stop, whose last snapshot compacts the log away
                    logs = list(run_dir.glob("*/checkpoints/replay-log/*.log"))
                    disk.append(sum(p.stat().st_size for p in logs) / max(row["sent"] - row["lost"], 1))
            finally:
                server.close()
            rates[mode].append(row["inserts_per_s"])
    return {"rates": rates, "bytes_per_transition": statistics.median(disk) if disk else None}


def recovery(n: int, folder: Path) -> dict:
    obs, act = SHAPES[ENV]
    width = 2 * obs + act + 2
    journal = Journal(folder / "log")
    rows = np.random.default_rng(1).normal(size=(10_000, width)).astype(np.float32)
    t0 = time.perf_counter()
    for k in range(n):
        journal.append(k % 4, k // 4, "incarnation0", rows[k % len(rows)])
    journal.close()
    append_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec = read(folder / "log", width)
    buf = RingBuffer.of_run(n, 0, obs, act)
    buf.add_rows(rec.rows)
    rebuild_s = time.perf_counter() - t0
    assert buf.inserts == n and rec.dropped == 0
    return {"n": n, "bytes": record_size(width) * n, "append_us": 1e6 * append_s / n, "rebuild_s": rebuild_s}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=100_000, help="transitions per insert row")
    ap.add_argument("--repeat", type=int, default=3, help="insert rows per mode, interleaved")
    ap.add_argument("--recover", type=int, default=1_000_000, help="transitions in the recovery row")
    args = ap.parse_args()
    speed0 = host_speed()
    with tempfile.TemporaryDirectory() as tmp:
        ins = insert_rates(args.count, args.repeat, Path(tmp))
    with tempfile.TemporaryDirectory() as tmp:
        rec = recovery(args.recover, Path(tmp))
    speed1 = host_speed()
    slow = max(speed0, speed1) > 1.5 * min(speed0, speed1)
    on, off = (statistics.median(ins["rates"][m]) for m in ("log on", "log off"))
    print(f"host check: {speed0:.2f} s before, {speed1:.2f} s after{' (SLOWED: figures unreliable)' if slow else ''}")
    print(f"inserts/s ({ENV}, {args.count} per row, {args.repeat} rows each, interleaved): log on median "
          f"{on:,.0f} {[round(x) for x in ins['rates']['log on']]}, log off median {off:,.0f} "
          f"{[round(x) for x in ins['rates']['log off']]}; ratio on/off {on / off:.2f}")
    print(f"disk: {ins['bytes_per_transition']:.0f} bytes per transition on the log")
    print(f"recovery: {rec['n']:,} transitions ({rec['bytes'] / 2**20:.0f} MiB of log) read and put back in D in "
          f"{rec['rebuild_s']:.2f} s; appending them took {rec['append_us']:.2f} us each")


if __name__ == "__main__":
    main()
