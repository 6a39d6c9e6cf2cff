"""What one message costs the replay server, in CPU-seconds, beside a bare Zenoh endpoint's cost for the
same messages, and the same figures for an earlier commit's server in the same run.

* **insert**: one client publishes M messages on the learners' keys (congestion control BLOCK); the
  server's CPU time (/proc, all its threads) from just before the first put until its status has counted
  them all, divided by M. Rows: single Transitions, and Transitions groups of G (what learners send).
  The bare subscriber (bench/replay_client.py --role bare-sub) gets the same messages and only counts them.
* **sample**: one closed-loop client asks for one mini-batch of B = 100 at a time; the server's CPU time
  over the window divided by the requests answered. The bare queryable (--role floor) answers each with a
  pre-encoded reply of the same shape.
* **before**: `--before REV` runs that commit's server and clients (a git worktree) in the same run, so
  that before and after share the host's state, every row of it (its single inserts are the message of
  its protocol: `transition` before version 2).

The insert log is on (the server's default), in a fresh run folder per row. The host's speed is checked
before and after (bench/journal.py's fixed numpy loop) and a run whose two checks differ by more than
half is flagged; every row carries the commit it measured and the checks.

    python -m bench.cost [--before REV] [--messages 20000] [--groups 0 16 64] [--repeat 3] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from bench.journal import host_speed
from bench.replay import ROOT, SHAPES, START_TIMEOUT_S, Client, Floor, Server, cpu_seconds, stop_process
from proto.runinfo import commit_of
from proto.waiting import until

ENV = "Hopper-v5"
BATCH = 100


def commit(root: Path) -> str:
    full = commit_of(root)
    return full[:7] + full[40:]  # the short hash, "+changes" kept


def insert_cost(procs, logdir: Path, root: Path, messages: int, group: int, bare: bool, tag: str) -> dict:
    """Server (or bare subscriber) CPU-seconds per message for `messages` messages of `group` transitions
    (0: single Transitions)."""
    obs, act = SHAPES[ENV]
    per = max(group, 1)
    if bare:
        target = Floor(procs, logdir, ENV, role="bare-sub")
        args = target.client_args()
        pid = target.pid
    else:
        run_dir = logdir / f"run-{tag}"
        server = Server(procs, logdir, ENV, capacity=10**6, extra=["--run-dir", str(run_dir)], root=root)
        args, pid = server.client_args(), server.pid
    inserter = Client(procs, logdir, f"insert-{tag}", ["--role", "insert", *args, "--learners", "4", "--obs-dim",
                                                        str(obs), "--act-dim", str(act),
                                                        *(["--group", str(group)] if group else [])], root=root)
    try:
        inserter.recv(START_TIMEOUT_S)
        if bare:
            def counted() -> int:
                target.proc.send({"cmd": "count"})
                return target.proc.recv(10.0)["count"]
        else:
            base = server.wait_status(lambda s: True, 5.0, "a replay status").inserts

            def counted() -> int:
                st = server.status
                return (st.inserts - base) // per if st is not None else 0
        c0 = cpu_seconds(pid)
        t0 = time.monotonic()
        inserter.send({"cmd": "insert", "count": messages * per})
        inserter.recv(timeout=600.0)
        if not until(lambda: counted() >= messages, 120.0, every=0.01):
            raise RuntimeError(f"timed out after 120 s waiting for {messages} messages counted")
        wall = time.monotonic() - t0
        cpu = cpu_seconds(pid) - c0
    finally:
        inserter.quit()
        inserter.finish()
        (target if bare else server).close()
    return {"kind": "insert", "target": "bare subscriber" if bare else "server", "group": group,
            "messages": messages, "cpu_us_per_message": 1e6 * cpu / messages,
            "cpu_us_per_transition": 1e6 * cpu / (messages * per), "transitions_per_s": messages * per / wall}


def sample_cost(procs, logdir: Path, root: Path, seconds: float, bare: bool, tag: str, batches: int = 1,
                prefill: int = 20_000) -> dict:
    """Server (or bare queryable) CPU-seconds per request of `batches` mini-batches of BATCH, closed loop."""
    obs, act = SHAPES[ENV]
    if bare:
        target = Floor(procs, logdir, ENV)
        args, pid = target.client_args(), target.pid
    else:
        server = Server(procs, logdir, ENV, capacity=prefill, extra=["--run-dir", str(logdir / f"run-{tag}")],
                        root=root)
        args, pid = server.client_args(), server.pid
        filler = Client(procs, logdir, f"fill-{tag}", ["--role", "insert", *args, "--learners", "4", "--obs-dim",
                                                        str(obs), "--act-dim", str(act)], root=root)
        filler.recv(START_TIMEOUT_S)
        filler.send({"cmd": "insert", "count": prefill})
        filler.recv(timeout=600.0)
        server.wait_inserts(prefill, stall_s=10.0)
        filler.quit()
        filler.finish()
    sampler = Client(procs, logdir, f"sample-{tag}", ["--role", "sample", *args], root=root)
    try:
        sampler.recv(START_TIMEOUT_S)
        warm = 0.5
        start = time.time() + 0.2
        sampler.send({"cmd": "sample", "batch_size": BATCH, "mode": "saturating", "rate": 0, "start": start,
                      "warmup": warm, "duration": seconds, **({"batches": batches} if batches > 1 else {})})
        time.sleep(max(0.0, start + warm - time.time()))  # the measured window's start (timing, not a sync)
        c0 = cpu_seconds(pid)
        time.sleep(seconds)
        cpu = cpu_seconds(pid) - c0
        res = sampler.recv(timeout=60.0)
    finally:
        sampler.quit()
        sampler.finish()
        (target if bare else server).close()
    n = len(res["latencies_ms"])
    if res["errors"] or not n:
        raise RuntimeError(f"sampling {tag}: {res['errors']} errors ({res['first_error']}), {n} replies")
    return {"kind": "sample", "target": "bare queryable" if bare else "server", "batch_size": BATCH,
            "group": batches, "requests": n, "cpu_us_per_message": 1e6 * cpu / n, "requests_per_s": n / seconds,
            "p50_ms": statistics.median(res["latencies_ms"])}


def worktree(rev: str, where: Path) -> Path:
    subprocess.run(["git", "worktree", "add", "--detach", "-f", str(where), rev], cwd=ROOT, check=True,
                   capture_output=True)
    return where


def run(before: str | None, messages: int, groups: tuple[int, ...], repeat: int, seconds: float, log=print,
        samples: tuple[int, ...] = (1, 4)) -> dict:
    """Every row `repeat` times, interleaved; `groups`: the Transitions sizes of the insert rows (0: single
    Transitions); `samples`: the mini-batches of BATCH per request of the sample rows (4 is a learner's
    request at one update per time step: learner/batches.py)."""
    procs: list[subprocess.Popen] = []
    rows: list[dict] = []
    speed0 = host_speed()
    with tempfile.TemporaryDirectory(prefix="bench-cost-") as tmp:
        logdir = Path(tmp)
        trees = {"after": ROOT}
        if before:
            trees["before"] = worktree(before, logdir / "before")
        names = {name: commit(root) for name, root in trees.items()}
        plan: list[tuple[str, str, int, bool]] = []  # (kind, code, group or batches, bare)
        for name in trees:
            plan += [("insert", name, g, False) for g in groups]
            plan += [("sample", name, k, False) for k in samples]
        plan += [("insert", "bare", g, True) for g in groups] + [("sample", "bare", k, True) for k in samples]
        try:
            for r in range(repeat):  # interleaved, so that a slow spell of the host hits every row alike
                for kind, code, g, bare in plan:
                    root = trees.get(code, ROOT)
                    tag = f"{code}-{kind}-{g}-{r}"
                    row = (insert_cost(procs, logdir, root, messages, g, bare, tag) if kind == "insert"
                           else sample_cost(procs, logdir, root, seconds, bare, tag, batches=g))
                    rows.append({**row, "code": code, "commit": names.get(code, names["after"])})
                    log(f"  {kind} {code} {g}: {row['cpu_us_per_message']:.1f} us/message")
        finally:
            for p in procs:
                stop_process(p)
            if before:
                subprocess.run(["git", "worktree", "remove", "--force", str(trees["before"])], cwd=ROOT,
                               capture_output=True)
    speed1 = host_speed()
    slow = max(speed0, speed1) > 1.5 * min(speed0, speed1)
    for row in rows:
        row["host_check_s"] = [round(speed0, 3), round(speed1, 3)]
    return {"rows": rows, "host_check_s": [speed0, speed1], "host_slowed": slow, "messages": messages,
            "groups": list(groups), "repeat": repeat, "env": ENV}


def summary(res: dict) -> list[dict]:
    """Medians over the repetitions, per (kind, code, group)."""
    keys: dict[tuple, list[dict]] = {}
    for r in res["rows"]:
        keys.setdefault((r["kind"], r["code"], r.get("group", 0)), []).append(r)
    out = []
    for (kind, code, g), rs in keys.items():
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0] if isinstance(rs[0][k], float)}
        out.append({"kind": kind, "code": code, "group": g, "commit": rs[0]["commit"], "n": len(rs),
                    "all_us": [round(r["cpu_us_per_message"], 1) for r in rs], **med})
    return out


def markdown(res: dict) -> str:
    s = summary(res)
    bare = {(r["kind"], r["group"]): r["cpu_us_per_message"] for r in s if r["code"] == "bare"}
    h0, h1 = res["host_check_s"]
    out = [f"Host check {h0:.2f} s before, {h1:.2f} s after"
           f"{' (SLOWED: these figures are not reliable)' if res['host_slowed'] else ''}; {res['env']}, medians "
           f"of {res['repeat']} interleaved repetitions.", "",
           "| what | code (commit) | per message | CPU us per message | per transition | x bare | rate |",
           "|---|---|---|---:|---:|---:|---:|"]
    for r in sorted(s, key=lambda r: (r["kind"], r["group"], ["before", "after", "bare"].index(r["code"]))):
        if r["kind"] == "insert":
            what = (f"{r['group']} transitions (Transitions)" if r["group"] else
                    "1 transition (Transition, v1)" if r["code"] == "before" else "1 transition (Transitions of one)")
            per_t = f"{r['cpu_us_per_transition']:.2f}"
            rate = f"{r['transitions_per_s']:,.0f} transitions/s"
        else:
            what, per_t = f"{r['group']} mini-batch{'es' if r['group'] > 1 else ''} of {BATCH}", ""
            rate = f"{r['requests_per_s']:,.0f} requests/s"
        b = bare.get((r["kind"], r["group"]))
        ratio = r["cpu_us_per_message"] / b if b else None
        out.append(f"| {r['kind']} | {r['code']} ({r['commit']}) | {what} | {r['cpu_us_per_message']:.1f} "
                   f"{r['all_us']} | {per_t} | {'' if r['code'] == 'bare' or ratio is None else f'{ratio:.2f}'} "
                   f"| {rate} |")
    return "\n".join(out) + "\n" + verdicts(s, bare)


TARGETS = {"insert": 2.0, "sample": 1.5}  # server CPU a message at most this many times the bare endpoint's
MIN_INSERTS_S = 50_000  # transitions a second from one client


def verdicts(s: list[dict], bare: dict) -> str:
    """Each target, met or missed by how much, from the medians of `summary`."""
    out = []
    for r in sorted(s, key=lambda r: (r["kind"], r["group"])):
        b = bare.get((r["kind"], r["group"]))
        if r["code"] != "after" or not b or (r["kind"] == "insert" and not r["group"]):
            continue
        ratio, target = r["cpu_us_per_message"] / b, TARGETS[r["kind"]]
        what = (f"an insert message of {r['group']} transitions" if r["kind"] == "insert"
                else f"a request of {r['group']} mini-batch{'es' if r['group'] > 1 else ''} of {BATCH}")
        out.append(f"- {what}: {ratio:.2f}x the bare endpoint's, target at most {target:g}x: "
                   + ("met" if ratio <= target else f"**missed**, by {ratio / target:.1f}x"))
    rates = [r["transitions_per_s"] for r in s if r["kind"] == "insert" and r["code"] == "after"]
    if rates:
        out.append(f"- inserts from one client: {max(rates):,.0f} transitions/s at most, target at least "
                   f"{MIN_INSERTS_S:,}: {'met' if max(rates) >= MIN_INSERTS_S else '**missed**'}")
    return ("\nAgainst the targets:\n" + "\n".join(out) + "\n") if out else ""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", help="an earlier commit whose server is measured in the same run")
    ap.add_argument("--messages", type=int, default=20_000, help="messages per insert row")
    ap.add_argument("--groups", type=int, nargs="+", default=[0, 16, 64],
                    help="transitions per Transitions message of the insert rows (0: single Transitions)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=5.0, help="sampling window")
    ap.add_argument("--json", help="also write the raw rows to this file")
    a = ap.parse_args()
    res = run(a.before, a.messages, tuple(a.groups), a.repeat, a.seconds)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2) + "\n")
    print(markdown(res))


if __name__ == "__main__":
    main()
