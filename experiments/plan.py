"""python -m experiments plan GRID.toml: what a grid at the paper's budget costs, and how many seeds its
comparisons need, from what was measured on this machine; into `<grid file's stem>-cost.md` beside it.

- Cost per run: the seconds per 10k environment steps of each method on Hopper-v5 (bench/METHODS.json:
  TD3, N = 4, every flag at its default, on this 2-core machine), scaled per env by the cost of one TD3
  update of that env's network sizes against Hopper-v5's, timed here side by side; Ant-v5's measured
  10^6-step runs (results/ant-1m) beside it where they are complete.
- Seeds: the pairs a two-sided paired test needs for 80% power at α to see the paper's Table 1 gaps
  (IPE-TD3 over ESO-TD3 and over TD3, per env), with the spread of paired AUC differences measured on
  Hopper-v5 at 100k steps (results/hopper-100k: the sd of IPE-TD3 − ESO-TD3 over ESO-TD3's AUC IQM).
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path

from experiments.grid import Grid, load_grid
from proto.runinfo import RUN_MARKER

ROOT = Path(__file__).resolve().parent.parent
CORES_HERE = 2
NODE_CORES = 32
SPREAD = (278.0, 837.0)  # results/hopper-100k: sd of the IPE − ESO AUC differences, ESO-TD3's AUC IQM


def update_ms(envs: list[str], reps: int = 5, updates: int = 50) -> dict[str, float]:
    """The median time of one TD3 update (the paper's 400-300 networks, B = 100) per env, interleaved."""
    import torch

    from learner.algorithm import build_algorithm
    from learner.envs import env_dims, make_env
    from learner.nets import Batch
    from proto import RunConfig

    torch.set_num_threads(1)
    algos, batches = {}, {}
    for env in envs:
        cfg = RunConfig(env=env)
        e = make_env(env, "td3")
        dims = env_dims(e)
        e.close()
        algos[env] = build_algorithm(cfg, dims, torch.device("cpu"), 0)
        o, a = dims.obs_dim, dims.act_dim
        batches[env] = Batch(torch.randn(100, o), torch.rand(100, a) * 2 - 1, torch.randn(100), torch.randn(100, o),
                             torch.zeros(100))
    times: dict[str, list[float]] = {env: [] for env in envs}
    for _ in range(reps):
        for env in envs:
            algo, batch = algos[env], batches[env]
            t0 = time.perf_counter()
            for _ in range(updates):
                algo.update(batch, 0.0, False)
            times[env].append(1000 * (time.perf_counter() - t0) / updates)
    return {env: statistics.median(ts) for env, ts in times.items()}


def pairs_needed(rel_sd: float, gap: float, alpha: float, power: float = 0.8) -> int | None:
    """The fewest pairs whose paired t-test detects a mean difference of `gap` (a share of the mean) with
    `power` at `alpha`, for differences of sd `rel_sd` (the same share); None past 100,000."""
    from experiments.stats import detectable

    if gap <= 0:
        return None
    n = 3
    while n <= 100_000:
        if detectable(rel_sd, n, alpha, power) <= gap:
            return n
        n = n + 1 if n < 200 else int(n * 1.05)
    return None


def plan(path: Path) -> Path:
    from experiments.report import PAPER_TABLE1

    grid: Grid = load_grid(path)
    methods = {r["method"]: r["s_per_10k"] for r in json.loads((ROOT / "bench" / "METHODS.json").read_text())
               if r["algo"] == "td3"}
    ms = update_ms(["Hopper-v5", *[e for e in grid.envs if e != "Hopper-v5"]])
    rel_sd = SPREAD[0] / SPREAD[1]
    lines = [f"# What `{path.name}` costs, and the seeds its comparisons need", "",
             f"Written by `python -m experiments plan {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}` "
             f"({time.strftime('%Y-%m-%d')}), from what was measured on this {CORES_HERE}-core machine "
             "(experiments/plan.py says how).", "",
             "## Per run", "",
             "| env | one TD3 update (ms, here) | against Hopper-v5 | " + " | ".join(
                 f"{v.label}: box-h" for v in grid.variants) + " |",
             "|---|---:|---:|" + "---:|" * len(grid.variants)]
    box_hours = {}
    for env in grid.envs:
        factor = ms[env] / ms["Hopper-v5"]
        row = []
        for v in grid.variants:
            h = methods[v.method] * factor * grid.env_steps / 1e4 / 3600
            box_hours[(env, v.name)] = h
            row.append(f"{h:.1f}")
        lines.append(f"| {env} | {ms[env]:.2f} | {factor:.2f} | " + " | ".join(row) + " |")
    measured = []
    for run in sorted((ROOT / "results" / "ant-1m" / "runs").glob("*")):
        marker = run / RUN_MARKER
        if marker.is_file():
            m = json.loads(marker.read_text())
            measured.append(f"{m['variant']}: {m['wall_s'] / 3600:.1f} h ({m['env_steps']:,} env steps, seed "
                            f"{m['seed']}, at nice 19 beside other work)")
    lines += ["", "A box-hour is an hour of this 2-core machine with a run alone on it (the seconds per 10k "
              "environment steps of bench/METHODS.json, Hopper-v5, scaled by the update's cost per env). "
              + ("Ant-v5 at 10^6 steps, as run here (results/ant-1m): " + "; ".join(measured) + "."
                 if measured else "Ant-v5 at 10^6 steps as run here: not complete yet (results/ant-1m).")]
    runs = len(grid.runs())
    total = sum(box_hours[(s.env, s.variant.name)] for s in grid.runs())
    lines += ["", "## The grid", "",
              f"{len(grid.envs)} envs × {len(grid.variants)} methods × {len(grid.seeds)} seeds = **{runs} runs**, "
              f"**{total:,.0f} box-hours** here, {total * CORES_HERE:,.0f} core-hours, "
              f"**{total * CORES_HERE / NODE_CORES:,.0f} node-hours** on {NODE_CORES}-core nodes (16 learner steps "
              "of 2 cores a node: four four-learner runs at once), if a cluster core updates as fast as one here; "
              f"on 25 such nodes, about {total * CORES_HERE / NODE_CORES / 25 / 24:,.1f} days.", "",
              "## Seeds for the paper's gaps", "",
              f"Pairs for 80% power (two-sided paired t), with the sd of paired AUC differences measured here: "
              f"{SPREAD[0]:.0f} over ESO-TD3's AUC IQM {SPREAD[1]:.0f} on Hopper-v5 at 100k steps, "
              f"**{rel_sd:.0%} of the mean** (results/hopper-100k). The paper's gaps are its Table 1's final "
              "returns; whether that spread holds at 10^6 steps and on the other envs is what the first seeds "
              "of this grid tell, and the plan is redone with theirs.", "",
              "| env | IPE − ESO in Table 1 | pairs at α = 0.05 | at α = 0.05/4 (Holm over the envs) "
              "| IPE − TD3 in Table 1 | pairs at α = 0.05 |",
              "|---|---:|---:|---:|---:|---:|"]
    def need(gap: float, alpha: float) -> str:
        n = pairs_needed(rel_sd, gap, alpha)
        return "none (IPE below)" if gap <= 0 else (f"{n:,}" if n else "over 100,000")

    over_td3 = []
    for env in grid.envs:
        paper = PAPER_TABLE1.get(env.split("-")[0], {})
        if not paper:
            continue
        g_eso = (paper["ipe"] - paper["eso"]) / paper["eso"]
        g_td3 = (paper["ipe"] - paper["single"]) / paper["single"]
        over_td3.append(pairs_needed(rel_sd, g_td3, 0.05) or 0)
        lines.append(f"| {env} | {g_eso:+.1%} | {need(g_eso, 0.05)} | {need(g_eso, 0.05 / 4)} | {g_td3:+.1%} "
                     f"| {need(g_td3, 0.05)} |")
    lines += ["", f"The grid's {len(grid.seeds)} seeds are what the largest claimed gap of the guidance (IPE-TD3 "
              "over ESO-TD3 on Ant) needs at α = 0.05. The smaller ones need from three to twenty times more, and "
              f"on Hopper the paper has IPE-TD3 below ESO-TD3; the gaps over TD3 need {min(over_td3)} to "
              f"{max(over_td3)} pairs."]
    out = path.with_name(f"{path.stem}-cost.md")
    out.write_text("\n".join(lines) + "\n")
    return out
