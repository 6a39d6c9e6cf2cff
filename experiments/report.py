"""A grid folder's report, from its files alone: learning curves per env (PNG) and a table in the form
of the paper's Table 1 (Markdown), plus the guidance diagnostics of the guided runs.

Only complete runs (those with complete.json) count; the table says how many seeds each row has.
Final performance of a run = the mean of its last FINAL_POINTS evaluation points (each point the max
over learners of their 10-episode means, section 4.2); a row is the mean and the sample standard
deviation of that over seeds, with a 95% bootstrap interval of the mean (resampling seeds).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments.grid import Grid, GridError, Variant, load_grid
from experiments.runner import MARKER

FINAL_POINTS = 3
BOOTSTRAP = 10_000
# The paper's Table 1 (steady state after 10^6 environment steps, gym's MuJoCo v1 envs, 5 seeds).
PAPER_TABLE1 = {
    "Hopper": {"ipe": 3729.92, "reload": 3619.04, "eso": 3745.77, "drl": 3456.30, "single": 2555.85},
    "Walker2d": {"ipe": 5029.22, "reload": 4921.51, "eso": 4677.01, "drl": 4813.72, "single": 4455.51},
    "HalfCheetah": {"ipe": 11418.50, "reload": 11549.11, "eso": 11086.88, "drl": 11159.92, "single": 9695.92},
    "Ant": {"ipe": 5501.87, "reload": 5393.09, "eso": 4847.34, "drl": 4885.74, "single": 3760.50},
}


@dataclass
class Curve:
    """One run's curve.csv: environment steps, the max over learners and the mean over learners."""

    steps: np.ndarray
    max_return: np.ndarray
    mean_return: np.ndarray
    learners: int  # learners with at least one evaluation

    def final(self, column: str = "max_return") -> float:
        return float(np.mean(getattr(self, column)[-FINAL_POINTS:]))


def read_curve(path: Path) -> Curve:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise GridError(f"{path}: no evaluation rows")
    cols = [c for c in rows[0] if c.startswith("learner")]
    steps, mx, mean, seen = [], [], [], set()
    for r in rows:
        vals = [float(r[c]) for c in cols if r[c] != ""]
        seen |= {c for c in cols if r[c] != ""}
        steps.append(int(r["env_steps"]))
        mx.append(float(r["max_return"]))
        mean.append(sum(vals) / len(vals))
    return Curve(np.array(steps), np.array(mx), np.array(mean), len(seen))


def bootstrap_ci(values: list[float], n: int = BOOTSTRAP, seed: int = 0) -> tuple[float, float] | None:
    """95% percentile interval of the mean, resampling the values with replacement (None for < 2)."""
    if len(values) < 2:
        return None
    rng = np.random.default_rng(seed)
    a = np.asarray(values, dtype=float)
    means = a[rng.integers(0, len(a), size=(n, len(a)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for a single value)."""
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def complete_runs(folder: Path, grid: Grid) -> dict[tuple[str, str], dict[int, Path]]:
    """{(variant, env): {seed: run folder}} of the runs with a completion marker."""
    out: dict[tuple[str, str], dict[int, Path]] = {}
    for spec in grid.runs():
        run = folder / "runs" / spec.name
        if (run / MARKER).is_file() and (run / "curve.csv").is_file():
            out.setdefault((spec.variant.name, spec.env), {})[spec.seed] = run
    return out


def paper_value(variant: Variant, env: str) -> float | None:
    if variant.flags.get("algo", "td3") != "td3" or "updates-per-step" in variant.flags:
        return None
    return PAPER_TABLE1.get(env.split("-")[0], {}).get(variant.method)


def on_grid(x: np.ndarray, c: Curve, column: str) -> np.ndarray:
    return np.interp(x, c.steps, getattr(c, column))


def plot_env(folder: Path, grid: Grid, env: str, runs: dict[tuple[str, str], dict[int, Path]]) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    drawn = False
    for k, v in enumerate(grid.variants):
        seeds = runs.get((v.name, env), {})
        if not seeds:
            continue
        curves = [read_curve(p / "curve.csv") for p in seeds.values()]
        x = curves[0].steps
        colour = f"C{k % 10}"
        ys = np.stack([on_grid(x, c, "max_return") for c in curves])
        m, s = ys.mean(0), ys.std(0, ddof=1) if len(curves) > 1 else np.zeros_like(x, dtype=float)
        n_seeds = f"{len(curves)} seed" + ("s" if len(curves) > 1 else "")
        ax.plot(x, m, color=colour, label=f"{v.label} (max over learners, {n_seeds})")
        ax.fill_between(x, m - s, m + s, color=colour, alpha=0.15)
        if max(c.learners for c in curves) > 1:
            mean = np.stack([on_grid(x, c, "mean_return") for c in curves]).mean(0)
            ax.plot(x, mean, color=colour, linestyle="--", linewidth=1, label=f"{v.label} (mean over learners)")
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return (10 deterministic episodes)")
    ax.set_title(f"{env}: mean over seeds, band ± one standard deviation")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    path = folder / f"{env}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata={"Software": None})  # the same bytes from the same CSVs
    plt.close(fig)
    return path


def guidance(run: Path, d_search: float, rho: float) -> dict | None:
    """Per guided run: how beta moved and how the distances stood against eq. (2)'s thresholds."""
    try:
        rows = [json.loads(line) for line in (run / "periods.jsonl").read_text().splitlines() if line.strip()]
    except OSError:
        return None
    rows = [r for r in rows if r.get("d_best") is not None]
    if not rows:
        return None
    beta = np.array([r["beta"] for r in rows])
    d_best = np.array([r["d_best"] for r in rows])
    d_change = np.array([r["d_change"] if r["d_change"] is not None else 0.0 for r in rows])
    thr = np.maximum(rho * d_change, d_search)
    best = [r["best"] for r in rows]
    return {
        "periods": len(rows), "beta_median": float(np.median(beta)), "beta_min": float(beta.min()),
        "beta_max": float(beta.max()), "d_best_median": float(np.median(d_best)),
        "rho_d_change_median": float(np.median(rho * d_change)),
        "share_change_active": float(np.mean(rho * d_change > d_search)),
        "share_up": float(np.mean(d_best >= 1.5 * thr)), "share_down": float(np.mean(d_best < thr / 1.5)),
        "best_changes": sum(1 for a, b in zip(best, best[1:], strict=False) if a != b),
    }


def _fmt(x: float | None, digits: int = 0) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def table(folder: Path, grid: Grid, runs: dict[tuple[str, str], dict[int, Path]]) -> str:
    lines = [f"# {grid.name}: final performance", "",
             f"Each run's final performance is the mean of its last {FINAL_POINTS} evaluation points (each the max "
             "over learners of their 10-episode deterministic means, section 4.2); a cell is the mean ± the "
             "sample standard deviation of that over seeds. \"Mean over learners\" takes each point's mean over "
             "learners instead of the max. The interval is a 95% bootstrap interval of the mean over seeds "
             f"({BOOTSTRAP} resamples; with 3 seeds it is crude). Rebuild with `python -m experiments report`.", "",
             "The paper's column is its Table 1: gym's MuJoCo **v1** envs, **10^6** environment steps, 5 seeds; "
             f"these runs use gymnasium's **v5** envs and **{grid.env_steps:,}** environment steps, so compare the "
             "ordering of the methods, not the numbers.", "",
             "| env | variant | env steps | final (max over learners) | mean over learners | per seed | seeds "
             "| 95% interval | paper, Table 1 |",
             "|---|---|---:|---:|---:|---|---:|---|---:|"]
    for env in grid.envs:
        for v in grid.variants:
            seeds = runs.get((v.name, env), {})
            if not seeds:
                lines.append(f"| {env} | {v.label} | - | no complete run yet | | | 0 | | "
                             f"{_fmt(paper_value(v, env), 2)} |")
                continue
            curves = {s: read_curve(p / "curve.csv") for s, p in sorted(seeds.items())}
            finals = [c.final() for c in curves.values()]
            means = [c.final("mean_return") for c in curves.values()]
            m, sd = mean_std(finals)
            mm, msd = mean_std(means)
            ci = bootstrap_ci(finals)
            steps = sorted({int(c.steps[-1]) for c in curves.values()})
            reached = "/".join(f"{s:,}" for s in steps)
            lines.append(
                f"| {env} | {v.label} | {reached} | {m:.0f} ± {sd:.0f} | {mm:.0f} ± {msd:.0f} "
                f"| {' / '.join(f'{f:.0f}' for f in finals)} | {len(finals)} "
                f"| {'-' if ci is None else f'{ci[0]:.0f} to {ci[1]:.0f}'} | {_fmt(paper_value(v, env), 2)} |")
    guided = [(v, env) for env in grid.envs for v in grid.variants if v.method == "ipe" and runs.get((v.name, env))]
    if guided:
        lines += ["", "## Guidance (IPE runs, from periods.jsonl)", "",
                  "Per run, over its periods with a distance step: beta's median and range; the medians of D_best "
                  "and of rho·D_change against d_search; the share of periods where rho·D_change > d_search (the "
                  "tracking term of eq. (2) decides), where beta doubled (D_best ≥ 1.5·max(rho·D_change, d_search)) "
                  "and halved (D_best < max(...)/1.5); and how often the best learner b changed.", "",
                  "| env | variant | seed | periods | beta median (min-max) | D_best median | rho·D_change median "
                  "| tracking term decides | doubled | halved | b changed |",
                  "|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
        for v, env in guided:
            for seed, run in sorted(runs[(v.name, env)].items()):
                cfg = json.loads((run / "config.json").read_text())
                g = guidance(run, cfg["d_search"], cfg["rho"])
                if g is None:
                    continue
                lines.append(
                    f"| {env} | {v.label} | {seed} | {g['periods']} | {g['beta_median']:.3g} ({g['beta_min']:.3g}-"
                    f"{g['beta_max']:.3g}) | {g['d_best_median']:.3g} | {g['rho_d_change_median']:.3g} "
                    f"| {100 * g['share_change_active']:.0f}% | {100 * g['share_up']:.0f}% "
                    f"| {100 * g['share_down']:.0f}% "
                    f"| {g['best_changes']} of {g['periods'] - 1} |")
    pending = [s.name for s in grid.runs() if not (folder / "runs" / s.name / MARKER).is_file()]
    lines += ["", f"Complete runs: {len(grid.runs()) - len(pending)} of {len(grid.runs())}."
              + (f" Not yet complete: {', '.join(pending)}." if pending else "")]
    return "\n".join(lines) + "\n"


def report(folder: Path) -> list[Path]:
    """Write <folder>/table.md and <folder>/<env>.png; returns the paths written."""
    grid = load_grid(folder / "grid.toml")
    runs = complete_runs(folder, grid)
    written = []
    for env in grid.envs:
        p = plot_env(folder, grid, env, runs)
        if p is not None:
            written.append(p)
    path = folder / "table.md"
    path.write_text(table(folder, grid, runs))
    written.append(path)
    return written
