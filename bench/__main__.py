"""python -m bench: the speed benchmark; prints its tables and writes them to bench/RESULTS.md.

1. learner throughput: one learner inside the running system against the same update in a tight loop;
2. against a peer: the same measurement for Stable-Baselines3 TD3 (the optional `bench` extra);
3. the replay server: inserts/s, mini-batches/s and sample latency for 1..32 sampling clients;
4. scaling with N learners on this box;
5. the replay server's memory for 10^6 Ant-v5 transitions;
6. every algorithm's update against the time its matrix products alone take;
7. the replay server's CPU per inserted and per sampled message, beside a bare Zenoh endpoint's.

Every figure is a median over --reps runs. In (1) each system window sits between two windows of
one long-lived tight-loop process, and its ratio is against their mean, so a ratio compares
measurements taken a minute apart; a repetition in which the hypervisor stole CPU time (another
guest's work) is run again. `--quick` is the tiny configuration the tests run.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from bench.learner import ROOT, TightLoop, steal_seconds, system_run
from proto.runinfo import commit_of


@dataclass
class BenchConfig:
    quick: bool = False
    """Tiny configuration (seconds, one repetition, row 1 at 1 update per time step only, N = 2, quick
    replay bench): checks that every row runs."""
    out: Path = ROOT / "bench" / "RESULTS.md"
    """Where the Markdown tables go (also printed)."""
    json_out: Path | None = ROOT / "bench" / "results.json"
    """Raw figures of every run, for plots and later comparisons (none: not written)."""
    env: str = "Hopper-v5"
    """Env of rows 1, 2 and 4 (its shapes for the tight loop)."""
    reps: int = 5
    """Repetitions of rows 1 and 2 (interleaved); medians are reported."""
    seconds: float = 15.0
    """Measuring window of each run of rows 1, 2 and 4, after its warm-up."""
    scaling: tuple[int, ...] = (1, 2, 4, 8)
    """Learner counts N of row 4."""
    warmup_updates: int = 200
    """Updates every learner of a system run has done before its measuring window opens."""
    peer: bool = True
    """Row 2 (needs stable-baselines3: pip install -c constraints.txt -e '.[bench]')."""
    replay: bool = True
    """Rows 3 and 5."""
    floor: bool = True
    """Row 6: every algorithm's update against its matrix products' floor (bench/floor.py; also writes
    FLOOR.md and floor.json beside --out)."""
    cost: bool = True
    """Row 7: the replay server's CPU per message beside a bare Zenoh subscriber's and queryable's
    (bench/cost.py)."""
    max_steal: float = 0.02
    """A repetition of rows 1 and 2 in which the hypervisor took more than this many cores from the
    machine (steal time, /proc/stat) in any window is run again (another tenant's work, not ours)."""
    retries: int = 6
    """Repetitions that may be run again, in all, because of steal time."""

    def __post_init__(self) -> None:
        if self.quick:
            # N = 1 of row 4 is row 1's "1 update per time step" run again: the quick check runs N = 2 only.
            self.reps, self.seconds, self.scaling, self.retries = 1, 1.5, (2,), 0
            self.warmup_updates = 20


def machine() -> str:
    import torch

    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        mem = next(int(x.split()[1]) for x in open("/proc/meminfo") if x.startswith("MemTotal")) / 2**20
    except OSError:
        mem = float("nan")
    commit = commit_of(ROOT)[:12]
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB RAM, {gpu}; Linux {platform.release()}, "
            f"Python {platform.python_version()}, torch {torch.__version__}; commit {commit}")


def med(xs: list[float]) -> float:
    return statistics.median(xs) if xs else float("nan")


def fmt_runs(xs: list[float]) -> str:
    return ", ".join(f"{x:.1f}" for x in xs)


def learner_rows(cfg: BenchConfig, log) -> dict:
    """Rows 1 and 2, interleaved repetition by repetition."""
    from bench import peer

    # Row 1's configurations: one learner process, so it has a core to itself as the tight loop has.
    # "paper load": 4 updates per time step, what each learner of the paper's N = 4 run does
    # (Algorithm 1: N updates per time step); "1 update per step": TD3's own ratio, also SB3's.
    configs = {"paper load (4 updates per time step)": ["--updates-per-step", "4"],
               "1 update per time step": ["--updates-per-step", "1"]}
    if cfg.quick:
        # The check that every row runs: one configuration is the same code as two (a flag apart), and
        # row 2 compares SB3 with this one.
        configs = {k: v for k, v in configs.items() if k == "1 update per time step"}
    runs: dict[str, dict[str, list[float]]] = {k: {"tight": [], "system": [], "share": [], "update_ms": []}
                                               for k in configs}
    sb3: dict[str, list[float]] = {"learn": [], "train": []}
    use_peer = cfg.peer and peer.sb3_available()
    n_peer = max(200, int(cfg.seconds * 100))
    raw: list[dict] = []
    rep, retries, rerun = 0, cfg.retries, 0
    # One tight-loop process serves every window: the update does not know how often it is called.
    # Each system window sits between two tight windows (T S T S T): its ratio is against their
    # mean, which cancels a drift of the machine's speed over the minutes a repetition takes.
    with TightLoop(cfg.env) as loop:
        while rep < cfg.reps:
            rows: list[dict] = []

            def tight(rows: list[dict] = rows, rep: int = rep) -> dict:
                t = loop.window(cfg.seconds)
                rows.append({"what": "tight", "rep": rep, **t})
                log(f"[rep {rep + 1}/{cfg.reps}] tight loop: {t['updates_per_s']:.1f} updates/s")
                return t

            before = tight()
            pairs = {}
            for name, extra in configs.items():
                s = system_run(1, cfg.seconds, cfg.env, extra, warmup_updates=cfg.warmup_updates, log=log)
                rows.append({"what": "system", "config": name, "rep": rep, **s})
                after = tight()
                pairs[name] = (s["updates_per_s"], (before["updates_per_s"] + after["updates_per_s"]) / 2,
                               s["per_learner"][0]["update_share"], s["per_learner"][0]["update_ms"])
                log(f"[rep {rep + 1}/{cfg.reps}] system, {name}: {s['updates_per_s']:.1f} updates/s, "
                    f"{pairs[name][0] / pairs[name][1]:.3f} of the tight loop around it")
                before = after
            if use_peer:
                for loop_name, fn in (("learn", peer.sb3_td3_rate), ("train", peer.sb3_train_rate)):
                    st0, w0 = steal_seconds(), time.monotonic()
                    # --quick checks that the rows run: a short warm-up and a small buffer will do.
                    short = {"warmup": 20, **({"fill": 500} if loop_name == "train" else {})} if cfg.quick else {}
                    r = fn(env_id=cfg.env, measure_updates=n_peer, **short)
                    rows.append({"what": f"sb3-{loop_name}", "rep": rep, **r,
                                 "steal_cores": (steal_seconds() - st0) / (time.monotonic() - w0)})
                    log(f"[rep {rep + 1}/{cfg.reps}] SB3 TD3 {loop_name}: {r['updates_per_s']:.1f} updates/s")
            worst = max(r["steal_cores"] for r in rows)
            if worst > cfg.max_steal and retries > 0:
                # Another guest of the host took CPU time in this repetition: its ratios compare a
                # disturbed window with an undisturbed one. Keep it in the raw file, measure it again.
                log(f"[rep {rep + 1}/{cfg.reps}] steal time {worst:.3f} cores (> {cfg.max_steal}): once more")
                raw += [{**r, "discarded": "steal"} for r in rows]
                retries, rerun = retries - 1, rerun + 1
                continue
            raw += rows
            for name in configs:
                runs[name]["system"].append(pairs[name][0])
                runs[name]["tight"].append(pairs[name][1])
                runs[name]["share"].append(pairs[name][2])
                runs[name]["update_ms"].append(pairs[name][3])
            for k in sb3:
                sb3[k] += [r["updates_per_s"] for r in rows if r["what"] == f"sb3-{k}"]
            rep += 1
    kept = [r for r in raw if "discarded" not in r]
    return {"runs": runs, "sb3": sb3, "peer": use_peer, "raw": raw, "rerun": rerun,
            "max_steal": max((r["steal_cores"] for r in kept), default=0.0),
            "sb3_version": next((r.get("sb3_version") for r in raw if r["what"].startswith("sb3")), None)}


def scaling_rows(cfg: BenchConfig, log) -> list[dict]:
    rows = []
    cores = os.cpu_count() or 1
    for n in cfg.scaling:
        s = system_run(n, cfg.seconds, cfg.env, warmup_updates=cfg.warmup_updates, log=log,
                       start_timeout=300.0 + 30 * n)
        per = [p["updates_per_s"] for p in s["per_learner"].values()]
        rows.append({"learners": n, "env_steps_per_s": s["env_steps_per_s"], "updates_per_s": s["updates_per_s"],
                     "per_learner_updates_per_s": med(per), "updates_per_s_per_core": s["updates_per_s"] / cores,
                     "cores": cores})
        log(f"scaling N = {n}: {s['env_steps_per_s']:.1f} env steps/s, {s['updates_per_s']:.1f} updates/s")
    return rows


def markdown(cfg: BenchConfig, res: dict, elapsed: float) -> str:
    lr = res["learner"]
    out = [f"# Benchmark results{' (quick configuration)' if cfg.quick else ''}", "",
           f"Machine: {res['machine']}.  ",
           f"Command: `{res['command']}`, {datetime.date.today().isoformat()}, {elapsed / 60:.1f} min.  ",
           f"Every figure is the median of {cfg.reps} run(s) of {cfg.seconds:.0f} s each (all runs in "
           f"bench/results.json); rows 1 and 2 were measured interleaved, one repetition after the other. "
           f"Learners act through `--env-process auto` (on here for N = 1: {os.cpu_count()} cores).",
           "", "## 1. Learner throughput: in the running system against a tight loop", "",
           f"One learner of a real run on {cfg.env} (`deploy/local.sh --learners 1`: replay server, chief and "
           "learner processes, mini-batches over loopback Zenoh, distance reports, the period barrier and "
           "evaluations all live) against `TD3.update` of the same code (`learner.algorithm.build_algorithm`, "
           "the learner's torch settings: 1 thread, the paper's networks, B = 100) called back to back on "
           "random mini-batches of the same shapes. With N = 1 the learner is always the best one, so "
           "neither side has the IPE term.", "",
           "| configuration | tight loop, updates/s | in the system, updates/s | ratio | goal |",
           "|---|---:|---:|---:|---|"]
    for name, r in lr["runs"].items():
        # Each system window against the mean of the tight windows just before and after it.
        ratio = med([s / t for s, t in zip(r["system"], r["tight"], strict=True)])
        out.append(f"| {name} | {med(r['tight']):.1f} ({fmt_runs(r['tight'])}) | {med(r['system']):.1f} "
                   f"({fmt_runs(r['system'])}) | **{ratio:.3f}** | >= 0.95: {'met' if ratio >= 0.95 else 'MISSED'} |")
    out += ["", f"Ratio: the median over repetitions of in-system / the mean of the tight-loop windows just before "
            f"and after that system window (the tight column lists those means). Steal time "
            f"(CPU the hypervisor gave other guests) was at most {lr.get('max_steal', 0.0):.3f} cores in any kept "
            f"window; {lr.get('rerun', 0)} repetition(s) with more than {cfg.max_steal} were run again "
            "(bench/results.json keeps them, marked discarded).", "",
            "Where the rest of the learner's time goes: the ratio is (share of the learner's wall time inside "
            "`TD3.update`) x (one update in the tight loop / one update in the system). The first factor is the "
            "learner's own work besides updating (sampling, publishing, acting: with `--env-process` the "
            "acting half runs in a child process); the second is the update itself slowed by what else runs "
            "on the machine (the replay server, the chief, the env process, Zenoh's threads).", "",
            "| configuration | share of time in updates | one update in the system, ms "
            "| one update in the tight loop, ms |",
            "|---|---:|---:|---:|"]
    for name, r in lr["runs"].items():
        if r.get("share"):
            out.append(f"| {name} | {med(r['share']):.3f} | {med(r['update_ms']):.2f} | "
                       f"{med([1e3 / t for t in r['tight']]):.2f} |")
    out += ["", "## 2. Against a peer: Stable-Baselines3 TD3", ""]
    ours = med(lr["runs"]["1 update per time step"]["system"])
    if lr["peer"]:
        learn, train = med(lr["sb3"]["learn"]), med(lr["sb3"]["train"])
        out += [f"SB3 {lr['sb3_version']} TD3 with the same networks (net_arch 400-300, two critics), B = 100, "
                "lr 1e-3, policy delay 2, one gradient step per env step (train_freq 1, gradient_steps 1), "
                f"1 torch thread, on {cfg.env}, in the same benchmark run. `model.learn` is SB3's whole "
                "training loop, the counterpart of our learner in the system; `model.train` alone on a "
                "pre-filled buffer is its tight loop.", "",
                "| measurement | SB3 updates/s | ours, updates/s | ours / SB3 | goal |", "|---|---:|---:|---:|---|",
                f"| full loop: SB3 `learn` vs our learner in the system (1 update per time step) | {learn:.1f} "
                f"({fmt_runs(lr['sb3']['learn'])}) | {ours:.1f} | **{ours / learn:.2f}** | > 1: "
                f"{'met' if ours > learn else 'MISSED'} |",
                f"| tight loop: SB3 `train` vs our `TD3.update` | {train:.1f} ({fmt_runs(lr['sb3']['train'])}) | "
                f"{med(lr['runs']['1 update per time step']['tight']):.1f} | "
                f"{med(lr['runs']['1 update per time step']['tight']) / train:.2f} | |"]
    else:
        out.append("Not measured: stable-baselines3 is not installed (`pip install -c constraints.txt -e '.[bench]'`, "
                   "which deploy/setup.sh does).")
    if "replay" in res:
        from bench.replay import replay_markdown

        rp = res["replay"]
        paced16 = [r for r in rp["sampling"] if r["mode"] == "paced" and r["clients"] == 16]
        sat = [r for r in rp["sampling"] if r["mode"] == "saturating" and r["batch_size"] == 100
               and r["clients"] == max(x["clients"] for x in rp["sampling"])]
        need = 32 * ours
        sampling_md = replay_markdown(rp).split("### Replay server: memory")[0]  # memory: section 5
        out += ["", "## 3. Replay server", "", sampling_md.strip(), "", "Goals:"]
        if paced16:
            worst = max(r["p99_ms"] for r in paced16)
            out.append(f"- p99 sample latency at 16 paced clients: worst {worst:.2f} ms over the envs and batch "
                       f"sizes (goal <= 2 ms: {'met' if worst <= 2.0 else 'MISSED'}).")
        else:
            out.append("- p99 at 16 clients: not measured in this configuration.")
        if sat:
            got = min(r["batches_per_s"] for r in sat)
            out.append(f"- mini-batches/s for 32 learners at the rate of row 1 (32 x {ours:.0f} = {need:.0f}/s at "
                       f"B = 100): the server sustains {got:.0f}/s with {sat[0]['clients']} saturating clients "
                       f"(the lower of the two envs): {'met' if got >= need else 'MISSED'}.")
    if res.get("scaling"):
        rows = res["scaling"]
        out += ["", "## 4. Scaling with N learners on this box", "",
                f"`deploy/local.sh --learners N` on {cfg.env}, paper defaults (N updates per time step per learner), "
                f"measured over {cfg.seconds:.0f} s after every learner's warm-up.", "",
                "| N | env steps/s (all learners) | updates/s (all learners) | updates/s per learner | "
                "updates/s per core |", "|---:|---:|---:|---:|---:|"]
        for r in rows:
            out.append(f"| {r['learners']} | {r['env_steps_per_s']:.1f} | {r['updates_per_s']:.1f} | "
                       f"{r['per_learner_updates_per_s']:.1f} | {r['updates_per_s_per_core']:.1f} |")
        cores = rows[0]["cores"]
        out += ["", f"Why the curve looks like this: every learner does N updates per time step (Algorithm 1), so a "
                f"run of N learners needs N^2 updates per N environment steps: env steps/s = total updates/s / N. "
                f"Total updates/s rises while learners find free cores ({cores} here; the replay server and the "
                f"chief take little) and is flat once the cores are full, so from N = {cores} on env steps/s falls "
                f"roughly as 1/N and each learner's update rate as {cores}/N of a core. A bigger N buys exploration "
                f"(and, on more cores or machines, throughput), not speed on a fixed box."]
    if "replay" in res:
        from bench.replay import replay_markdown

        m = res["replay"]["memory"]
        memory_md = "### Replay server: memory" + replay_markdown(res["replay"]).split("### Replay server: memory")[1]
        out += ["", "## 5. Replay server memory", "", memory_md.split("\n", 1)[1].strip(), "",
                f"{m['transitions']:,} {m['env']} transitions: resident {m['rss_bytes'] / 2**20:,.0f} MiB against "
                f"{m['data_bytes'] / 2**20:,.0f} MiB of data; the server before any insert (the interpreter, numpy "
                f"and Zenoh) was {m['rss_empty_bytes'] / 2**20:,.0f} MiB, so the data costs "
                f"{(m['rss_bytes'] - m['rss_empty_bytes']) / m['data_bytes']:.2f} bytes per byte it needs."]
    if "floor" in res:
        fl = res["floor"]
        out += ["", "## 6. The update against its floor", "",
                "Each algorithm's update() at its paper batch size against the time its matrix products alone "
                "take at this core's GEMM rate, measured in the same run (`python -m bench.floor`: the count, "
                f"the method and every figure in FLOOR.md); one thread. Goal: at most {fl['goal_ratio']} for TD3 "
                "and SAC.", "",
                "| algorithm | network, B | MACs / update | GEMM rate (GFLOP/s) | floor (ms) | update (ms) | "
                "update / floor | B = 1 (ms) |", "|---|---|---:|---:|---:|---:|---:|---:|"]
        for name, c in fl["cases"].items():
            f = c["summary"]["cpu"]
            out.append(f"| {name} | {'-'.join(map(str, c['hidden']))}, {c['batch_size']} | {c['macs'] / 1e6:.1f} M | "
                       f"{f['mix_gflops']:.1f} | {f['floor_ms']:.2f} | {f['update_ms']:.2f} | **{f['ratio']:.2f}** | "
                       f"{f['b1_ms']:.2f} |")
    if "cost" in res:
        from bench import cost

        out += ["", "## 7. Replay server: CPU per message", "",
                "The server's CPU-seconds per message (/proc, all its threads; insert log on) beside a bare Zenoh "
                "subscriber's and a bare queryable's for the same messages (`python -m bench.cost`, which can run an "
                "earlier commit's server in the same run with `--before REV`; the method in its docstring).", "",
                cost.markdown(res["cost"]).rstrip("\n")]
    return "\n".join(out) + "\n"


def main() -> int:
    cfg = tyro.cli(BenchConfig, description=__doc__)
    t0 = time.monotonic()
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    res: dict = {"machine": machine(), "command": "python -m bench" + (" --quick" if cfg.quick else "")}
    log(f"benchmark on {res['machine']}")
    res["learner"] = learner_rows(cfg, log)
    if cfg.replay:
        from bench.replay import run_replay_bench

        ours = med(res["learner"]["runs"]["1 update per time step"]["system"])
        res["replay"] = run_replay_bench(cfg.quick, rate=ours, log=log)
    res["scaling"] = scaling_rows(cfg, log)
    if cfg.floor:
        import contextlib

        from bench import floor

        with contextlib.redirect_stdout(sys.stderr):  # its own table goes to FLOOR.md; stdout is RESULTS.md's
            res["floor"] = floor.main([*(["--quick"] if cfg.quick else []), "--out",
                                       str(cfg.out.parent / "FLOOR.md"), "--json-out",
                                       str(cfg.out.parent / "floor.json")])
    if cfg.cost:
        from bench import cost

        res["cost"] = cost.run(None, 2000 if cfg.quick else 20_000, (64,) if cfg.quick else (0, 16, 64),
                               1 if cfg.quick else 3, 0.5 if cfg.quick else 5.0, log=log,
                               samples=(1,) if cfg.quick else (1, 4))
    md = markdown(cfg, res, time.monotonic() - t0)
    print(md, end="")
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    cfg.out.write_text(md)
    if cfg.json_out is not None:
        cfg.json_out.write_text(json.dumps(res, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
