"""A grid folder's report, from its files alone: learning curves per env (PNG), a table in the form
of the paper's Table 1 (Markdown), the guidance diagnostics of the guided runs and, where the folder
declares them (`analysis.toml`), paired comparisons over seeds with rliable's figures beside.

Only complete runs (those with complete.json, and not degraded: experiments/grid.py) count; the table
says how many seeds each row has.
Two metrics per run, each over its evaluation points (each point the max over learners of their
10-episode means, section 4.2): AUC, the mean over all of them, and the final, the mean of the last
FINAL_POINTS. A row gives each as mean ± sample standard deviation over seeds and as the
interquartile mean with its 95% stratified bootstrap interval (experiments/stats.py).

    # analysis.toml: the comparisons of variant a - variant b, paired by seed, declared before the runs
    compare = [["ipe", "eso"], ["ipe", "single-x4"]]
    first = 24  # optional: each comparison also over every run's first 24 evaluations (secondary)
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chief.methods import METHODS
from experiments.grid import Grid, GridError, Variant, counts_as_complete, load_grid, marker_of, tomllib

FINAL_POINTS = 3
PAPER_STEPS = 1_000_000  # the budget of the paper's Table 1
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

    def auc(self, column: str = "max_return", points: int | None = None) -> float:
        """The mean over every evaluation point (the first `points` only, if given): the area under the
        curve per evaluation."""
        return float(np.mean(getattr(self, column)[:points]))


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


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for a single value)."""
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0


def complete_runs(folder: Path, grid: Grid) -> dict[tuple[str, str], dict[int, Path]]:
    """{(variant, env): {seed: run folder}} of the runs with a completion marker."""
    out: dict[tuple[str, str], dict[int, Path]] = {}
    for spec in grid.runs():
        run = folder / "runs" / spec.name
        if counts_as_complete(run, grid) and (run / "curve.csv").is_file():
            out.setdefault((spec.variant.name, spec.env), {})[spec.seed] = run
    return out


def paper_value(variant: Variant, env: str) -> float | None:
    if variant.flags.get("algo", "td3") != "td3" or "updates-per-step" in variant.flags:
        return None
    return PAPER_TABLE1.get(env.split("-")[0], {}).get(variant.method)


def paper_mark(grid: Grid, variant: Variant, env: str) -> float | None:
    """The paper's Table 1 value a plot marks for `variant`: only at the paper's budget, since Table 1 is a
    steady state after 10^6 steps and a shorter curve is not expected to reach it."""
    return paper_value(variant, env) if grid.env_steps >= PAPER_STEPS else None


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
        paper = paper_mark(grid, v, env)
        if paper is not None:
            ax.axhline(paper, color=colour, linestyle=":", linewidth=1, label=f"{v.label}: the paper's Table 1 "
                       f"({paper:.0f}, v1 env)")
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


def _adapts_beta(method: str) -> bool:
    """Runs whose guidance the report shows: beta by eq. (2) (chief/methods/)."""
    return method in METHODS and METHODS[method].adapts_beta


def _fmt(x: float | None, digits: int = 0) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def scores_of(runs: dict[tuple[str, str], dict[int, Path]], grid: Grid, env: str,
              first: int | None = None) -> dict[str, dict[str, dict]]:
    """{variant: {metric: {seed: value}}} of an env's complete runs; with `first`, also "auc_first",
    the AUC of each run's first `first` evaluations."""
    out: dict[str, dict[str, dict]] = {}
    for v in grid.variants:
        seeds = runs.get((v.name, env), {})
        if seeds:
            curves = {s: read_curve(p / "curve.csv") for s, p in sorted(seeds.items())}
            out[v.name] = {m: {s: metric(c, m) for s, c in curves.items()} for m in ("auc", "final", "auc_mean")}
            if first:
                out[v.name]["auc_first"] = {s: c.auc(points=first) for s, c in curves.items()}
    return out


def _analysis(folder: Path) -> dict:
    path = folder / "analysis.toml"
    return tomllib.loads(path.read_text()) if path.is_file() else {}


def first_points(folder: Path) -> int | None:
    """`first = K` in analysis.toml: the comparisons also over each run's first K evaluations."""
    k = _analysis(folder).get("first")
    if k is not None and not (isinstance(k, int) and not isinstance(k, bool) and k >= 1):
        raise GridError(f"{folder / 'analysis.toml'}: first is a number of evaluations (>= 1), not {k!r}")
    return k


def declared(folder: Path, grid: Grid) -> list[tuple[Variant, Variant]]:
    """The paired comparisons `analysis.toml` declares ([a, b]: a - b), checked against the grid."""
    path = folder / "analysis.toml"
    raw = _analysis(folder)
    by_name = {v.name: v for v in grid.variants}
    pairs = []
    for pair in raw.get("compare", []):
        if not (isinstance(pair, list) and len(pair) == 2 and all(p in by_name for p in pair)):
            raise GridError(f"{path}: compare holds pairs of the grid's variants, not {pair!r}")
        pairs.append((by_name[pair[0]], by_name[pair[1]]))
    return pairs


METRICS = {"auc": "AUC", "final": "final", "auc_mean": "AUC of the mean over learners"}


def metric(c: Curve, name: str) -> float:
    return {"auc": c.auc, "final": c.final, "auc_mean": lambda: c.auc("mean_return")}[name]()


def _iqm_cell(point: float, low: float, high: float) -> str:
    return f"{point:.0f} [{low:.0f}, {high:.0f}]"


def table(folder: Path, grid: Grid, runs: dict[tuple[str, str], dict[int, Path]]) -> str:
    from experiments import stats

    lines = [f"# {grid.name}: performance", "",
             "Two metrics per run, over its evaluation points (each the max over learners of their 10-episode "
             "deterministic means, section 4.2): **AUC**, the mean over all its points, and the **final**, the "
             f"mean of its last {FINAL_POINTS}. Each is given as the mean ± the sample standard deviation over "
             "seeds; AUC also as the interquartile mean (IQM) over runs with its 95% stratified bootstrap interval "
             f"(rliable, {stats.REPS} resamples; over 3 runs the IQM is their mean and the interval hardly more "
             "than their range). \"Mean over learners\" is the final of each point's mean over learners instead "
             "of the max. Rebuild with `python -m experiments report`.", "",
             "The paper's column is its Table 1: gym's MuJoCo **v1** envs, **10^6** environment steps, 5 seeds; "
             f"these runs use gymnasium's **v5** envs and **{grid.env_steps:,}** environment steps, so compare the "
             "ordering of the methods, not the numbers.", "",
             "| env | variant | env steps | seeds | AUC | AUC IQM [95%] | final "
             "| mean over learners | per seed: AUC / final | paper, Table 1 |",
             "|---|---|---:|---:|---:|---:|---:|---:|---|---:|"]
    for env in grid.envs:
        scores = scores_of(runs, grid, env)
        auc_iqm = stats.iqm({k: list(v["auc"].values()) for k, v in scores.items()})
        for v in grid.variants:
            seeds = runs.get((v.name, env), {})
            if not seeds:
                lines.append(f"| {env} | {v.label} | - | 0 | no complete run yet | | | | | "
                             f"{_fmt(paper_value(v, env), 2)} |")
                continue
            curves = {s: read_curve(p / "curve.csv") for s, p in sorted(seeds.items())}
            aucs, finals = scores[v.name]["auc"], scores[v.name]["final"]
            m, sd = mean_std(list(finals.values()))
            a, asd = mean_std(list(aucs.values()))
            mm, msd = mean_std([c.final("mean_return") for c in curves.values()])
            steps = sorted({int(c.steps[-1]) for c in curves.values()})
            reached = "/".join(f"{s:,}" for s in steps)
            per_seed = ", ".join(f"s{s} {aucs[s]:.0f} / {finals[s]:.0f}" for s in curves)
            lines.append(
                f"| {env} | {v.label} | {reached} | {len(curves)} | {a:.0f} ± {asd:.0f} "
                f"| {_iqm_cell(*auc_iqm[v.name])} "
                f"| {m:.0f} ± {sd:.0f} | {mm:.0f} ± {msd:.0f} | {per_seed} "
                f"| {_fmt(paper_value(v, env), 2)} |")
    lines += comparisons(folder, grid, runs)
    guided = [(v, env) for env in grid.envs for v in grid.variants
              if _adapts_beta(v.method) and runs.get((v.name, env))]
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
    pending = [s.name for s in grid.runs() if not counts_as_complete(folder / "runs" / s.name, grid)]
    degraded = [s.name for s in grid.runs() if not grid.count_degraded
                and (marker_of(folder / "runs" / s.name) or {}).get("degraded")]
    lines += ["", f"Complete runs: {len(grid.runs()) - len(pending)} of {len(grid.runs())}."
              + (f" Not yet complete: {', '.join(pending)}." if pending else "")
              + (f" Left out as degraded (fewer learners at the end than asked): {', '.join(degraded)}."
                 if degraded else "")]
    return "\n".join(lines) + "\n"


def comparisons(folder: Path, grid: Grid, runs: dict[tuple[str, str], dict[int, Path]]) -> list[str]:
    """The declared paired comparisons (analysis.toml), per env: every metric's paired test, Holm's
    correction over the comparisons on the primary metric (AUC), and rliable's P(a > b)."""
    from experiments import stats

    pairs = declared(folder, grid)
    if not pairs:
        return []
    lines = ["", "## Paired comparisons (declared in analysis.toml)", "",
             "Per comparison a − b, over the seeds both have: the mean of the paired differences; its 95% "
             "interval, the shifts that the exact sign-flip permutation test does not reject; that test's "
             "two-sided p (all 2^n flips), Holm-corrected over the comparisons for the primary metric, AUC; an "
             "exact sign test; how many seeds a is above b; and the smallest mean difference these n pairs "
             f"detect with {stats.POWER:.0%} power (paired t, from the differences' standard deviation) at α = "
             f"{stats.ALPHA} and, for AUC, at α = {stats.ALPHA}/k, the level Holm's first step judges the "
             "smallest of the k primary p values at.", "",
             "| env | a − b | metric | seeds | mean difference | 95% interval | p | p, Holm | sign test p "
             "| a above b | detectable (80%) | detectable at α/k | sd of differences |",
             "|---|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    better = ["", "## Probability of improvement (rliable, AUC)", "",
              "P(a > b): over every pair of a run of a and a run of b (not paired by seed), 1 where a's AUC is "
              "higher and ½ where equal; with its 95% stratified bootstrap interval.", "",
              "| env | a | b | runs of a, b | P(a > b) | 95% interval |", "|---|---|---|---:|---:|---|"]
    first = first_points(folder)
    metrics = dict(METRICS) | ({"auc_first": f"AUC of the first {first} evaluations"} if first else {})
    for env in grid.envs:
        scores = scores_of(runs, grid, env, first)
        done = [(a, b) for a, b in pairs if a.name in scores and b.name in scores]
        tests = {(a.name, b.name, m): stats.paired(scores[a.name][m], scores[b.name][m])
                 for a, b in done for m in metrics}
        primary = {(a.name, b.name): t.p for a, b in done if (t := tests[(a.name, b.name, "auc")]) is not None}
        adjusted = dict(zip(primary, stats.holm(list(primary.values())), strict=True))
        for a, b in done:
            for m, label in metrics.items():
                t = tests[(a.name, b.name, m)]
                if t is None:
                    continue
                holm = _fmt(adjusted.get((a.name, b.name)), 3) if m == "auc" else "-"
                strict = (f"{stats.detectable(t.sd, len(t.seeds), stats.ALPHA / len(primary)):.0f}"
                          if m == "auc" and primary else "-")
                lines.append(f"| {env} | {a.label} − {b.label} | {label} | {len(t.seeds)} | {t.mean:+.0f} "
                             f"| {t.low:+.0f} to {t.high:+.0f} | {t.p:.3f} | {holm} | {t.sign_p:.3f} "
                             f"| {int((t.diffs > 0).sum())} of {len(t.seeds)} | {t.detectable:.0f} | {strict} "
                             f"| {t.sd:.0f} |")
            x, y = tuple(scores[a.name]["auc"].values()), tuple(scores[b.name]["auc"].values())
            p, low, high = stats.improvement(x, y)
            better.append(f"| {env} | {a.label} | {b.label} | {len(x)}, {len(y)} | {p:.2f} | {low:.2f} to {high:.2f} |")
    return lines + better


def plot_stats(folder: Path, grid: Grid, env: str, runs: dict[tuple[str, str], dict[int, Path]]) -> list[Path]:
    """<env>-profiles.png (rliable's performance profiles of AUC: the share of runs above each score)
    and <env>-improvement.png (P(a > b) with its interval), for the declared comparisons' variants."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments import stats

    pairs = declared(folder, grid)
    scores = scores_of(runs, grid, env)
    pairs = [(a, b) for a, b in pairs if a.name in scores and b.name in scores]
    if not pairs:
        return []
    names = list(dict.fromkeys(v.name for pair in pairs for v in pair))
    label = {v.name: v.label for v in grid.variants}
    colour = {v.name: f"C{k % 10}" for k, v in enumerate(grid.variants)}
    aucs = {n: list(scores[n]["auc"].values()) for n in names}
    everything = np.concatenate([np.asarray(v) for v in aucs.values()])
    taus = np.linspace(everything.min() - 50, everything.max() + 50, 101)
    prof = stats.profiles(aucs, taus)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for n in names:
        frac, low, high = prof[n]
        ax.plot(taus, frac, color=colour[n], label=f"{label[n]} ({len(aucs[n])} runs)")
        ax.fill_between(taus, low, high, color=colour[n], alpha=0.15)
    ax.set_xlabel("AUC τ (mean evaluation return over the run)")
    ax.set_ylabel("fraction of runs with AUC > τ")
    ax.set_title(f"{env}: performance profiles, 95% stratified bootstrap bands (rliable)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    out = [folder / f"{env}-profiles.png"]
    fig.tight_layout()
    fig.savefig(out[0], dpi=110, metadata={"Software": None})
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 1.4 + 0.5 * len(pairs)))
    for k, (a, b) in enumerate(pairs):
        p, low, high = stats.improvement(tuple(aucs[a.name]), tuple(aucs[b.name]))
        ax.plot([low, high], [k, k], color=colour[a.name], linewidth=6, alpha=0.5, solid_capstyle="butt")
        ax.plot([p], [k], "|", color="black", markersize=14)
    ax.axvline(0.5, color="grey", linestyle="--", linewidth=1)
    ax.set_yticks(range(len(pairs)), [f"P({a.label} > {b.label})" for a, b in pairs], fontsize=8)
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.6, len(pairs) - 0.4)
    ax.set_xlabel("P(a > b) on AUC")
    ax.set_title(f"{env}: probability of improvement, 95% intervals (rliable)", fontsize=9)
    out.append(folder / f"{env}-improvement.png")
    fig.tight_layout()
    fig.savefig(out[1], dpi=110, metadata={"Software": None})
    plt.close(fig)
    return out


def report(folder: Path) -> list[Path]:
    """Write <folder>/table.md and <folder>/<env>.png; returns the paths written."""
    grid = load_grid(folder / "grid.toml")
    runs = complete_runs(folder, grid)
    written = []
    for env in grid.envs:
        p = plot_env(folder, grid, env, runs)
        if p is not None:
            written.append(p)
        written += plot_stats(folder, grid, env, runs)
    path = folder / "table.md"
    path.write_text(table(folder, grid, runs))
    written.append(path)
    return written
