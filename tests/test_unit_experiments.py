"""experiments/: the grid file, and the report's arithmetic on hand-made CSVs."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from experiments import stats
from experiments.grid import GridError, parse_grid
from experiments.report import guidance, read_curve, report

GRID = """
name = "hand"
envs = ["Hopper-v5"]
seeds = [0, 1, 2]
env_steps = 12000
flags = {eval-every = 4000}
[variants.ipe]
method = "ipe"
label = "IPE-TD3"
[variants.single-x4]
method = "single"
updates-per-step = 4
no-barrier = true
hidden = [64, 64]
"""


def test_a_grid_is_seeds_by_envs_by_variants_with_their_flags():
    g = parse_grid(GRID)
    runs = g.runs()
    assert [r.name for r in runs[:3]] == ["ipe__Hopper-v5__s0", "single-x4__Hopper-v5__s0", "ipe__Hopper-v5__s1"]
    assert len(runs) == 6
    assert runs[1].args() == ["--env", "Hopper-v5", "--seed", "0", "--env-steps", "12000", "--eval-every", "4000",
                              "--method", "single", "--updates-per-step", "4", "--no-barrier", "--hidden", "64", "64"]
    assert runs[1].variant.label == "single-x4" and runs[0].variant.label == "IPE-TD3"
    # What a run needs of the machine: its learners that update (single and drl: one).
    assert (runs[0].variant.updating_learners, runs[1].variant.updating_learners) == (4, 1)
    # Gradient updates per environment step: N for ipe (N learners, N each, N env steps a time step).
    assert (runs[0].variant.updates_per_env_step, runs[1].variant.updates_per_env_step) == (4, 4)
    drl = parse_grid(GRID.replace('method = "ipe"', 'method = "drl"')).variants[0]
    single = parse_grid(GRID.replace('method = "ipe"', 'method = "single"')).variants[0]
    assert (drl.updates_per_env_step, drl.updating_learners, single.updates_per_env_step) == (1, 1, 1)
    # A variant on some of the grid's seeds only: its runs are left out on the others, in grid order.
    some = parse_grid(GRID.replace("hidden = [64, 64]", "hidden = [64, 64]\nseeds = [2, 0]")).runs()
    assert [r.name for r in some] == ["ipe__Hopper-v5__s0", "single-x4__Hopper-v5__s0", "ipe__Hopper-v5__s1",
                                      "ipe__Hopper-v5__s2", "single-x4__Hopper-v5__s2"]
    serial = parse_grid(GRID.replace('method = "ipe"', 'method = "ipe"\nserial = true')).variants[0]
    assert (serial.updating_learners, serial.updates_per_env_step) == (1, 4)  # one process, IPE's updates


def test_a_plot_marks_the_papers_table1_value_only_at_the_papers_budget():
    from experiments.report import paper_mark

    ant = parse_grid(GRID.replace('"Hopper-v5"', '"Ant-v5"').replace("12000", "1000000"))
    ipe, x4 = ant.variants
    assert paper_mark(ant, ipe, "Ant-v5") == 5501.87  # Table 1, IPE-TD3 on Ant
    assert paper_mark(ant, x4, "Ant-v5") is None  # TD3 x4: not a row of the paper's
    assert paper_mark(parse_grid(GRID), parse_grid(GRID).variants[0], "Hopper-v5") is None  # 12000 steps


def test_the_time_left_is_the_cost_of_what_is_left_over_the_cores(tmp_path):
    """One complete ipe run of 12000 env steps took 600 s on 2 cores: 0.1 core-s per env step, 0.025 per
    update. Left: 2 ipe runs (0.1 each step) and 3 single-x4 runs (4 updates per step: 0.1 too)."""
    from experiments.runner import Runner, estimate_left

    r = Runner(parse_grid(GRID), tmp_path, cores=2, jobs=2)
    done = tmp_path / "runs" / "ipe__Hopper-v5__s0"
    done.mkdir(parents=True)
    (done / "complete.json").write_text(json.dumps({"wall_s": 600.0}))
    assert estimate_left(r) == pytest.approx(5 * 0.1 * 12000 / 2)


@pytest.mark.parametrize("change, message", [
    ('name = "hand"', "name must be"),
    ("seeds = [0, 1, 2]", "seeds must be"),
    ("[variants.ipe]", "unknown key"),
    ('method = "ipe"', "variants.ipe.seed: set by the grid itself"),
    ("env_steps = 12000", "env_steps must be"),
    ("no-barrier = true", "variants.single-x4.seeds must be"),
])
def test_a_bad_grid_gets_one_error_naming_the_key(change, message):
    bad = {'name = "hand"': 'name = "a/b"', "seeds = [0, 1, 2]": "seeds = [0, 0]",
           "[variants.ipe]": "colour = 1\n[variants.ipe]", 'method = "ipe"': 'method = "ipe"\nseed = 3',
           "env_steps = 12000": "env_steps = -5", "no-barrier = true": "seeds = [1, 3]"}[change]
    with pytest.raises(GridError, match=re.escape(message)):
        parse_grid(GRID.replace(change, bad, 1))


def _curve(path: Path, rows: list[tuple[int, list[float | str]]]) -> None:
    n = len(rows[0][1])
    lines = ["index,env_steps,max_return," + ",".join(f"learner{i}" for i in range(n))]
    for k, (steps, vals) in enumerate(rows):
        nums = [v for v in vals if v != ""]
        lines.append(f"{k + 1},{steps},{max(nums)}," + ",".join(str(v) for v in vals))
    path.write_text("\n".join(lines) + "\n")


def _run(folder: Path, name: str, rows, periods: list[dict] | None = None) -> None:
    run = folder / "runs" / name
    run.mkdir(parents=True)
    _curve(run / "curve.csv", rows)
    (run / "complete.json").write_text("{}")
    (run / "config.json").write_text(json.dumps({"d_search": 0.04, "rho": 2.0}))
    (run / "periods.jsonl").write_text("".join(json.dumps(p) + "\n" for p in periods or []))


def test_the_report_table_from_hand_made_csvs(tmp_path, few_resamples):
    (tmp_path / "grid.toml").write_text(GRID)
    # ipe, 3 seeds, 4 learners; learner 3 missing at the last point (a dead learner: empty cell).
    _run(tmp_path, "ipe__Hopper-v5__s0", [(4000, [10, 20, 30, 40]), (8000, [100, 200, 300, 400]),
                                          (12000, [1000, 2000, 3000, ""])],
         periods=[{"period": 1, "beta": 0.5, "best": -1, "d_best": 0.01, "d_change": None},
                  {"period": 2, "beta": 1.0, "best": 2, "d_best": 0.2, "d_change": 0.05},
                  {"period": 3, "beta": 2.0, "best": 2, "d_best": 0.3, "d_change": 0.02},
                  {"period": 4, "beta": 1.0, "best": 1, "d_best": 0.01, "d_change": 0.03}])
    _run(tmp_path, "ipe__Hopper-v5__s1", [(4000, [1, 1, 1, 1]), (8000, [2, 2, 2, 2]), (12000, [3, 3, 3, 3])])
    _run(tmp_path, "ipe__Hopper-v5__s2", [(4000, [5, 5, 5, 5]), (8000, [5, 5, 5, 5]), (12000, [5, 5, 5, 5])])
    _run(tmp_path, "single-x4__Hopper-v5__s0", [(4000, [7.0]), (8000, [8.0]), (12000, [9.0])])
    # An incomplete run is left out.
    (tmp_path / "runs" / "single-x4__Hopper-v5__s1").mkdir()
    written = report(tmp_path)
    assert {p.name for p in written} == {"Hopper-v5.png", "table.md"}
    assert (tmp_path / "Hopper-v5.png").stat().st_size > 10_000

    c = read_curve(tmp_path / "runs" / "ipe__Hopper-v5__s0" / "curve.csv")
    assert c.final() == pytest.approx((40 + 400 + 3000) / 3)
    assert c.final("mean_return") == pytest.approx((25 + 250 + 2000) / 3)
    assert c.learners == 4
    text = (tmp_path / "table.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| Hopper-v5 | IPE-TD3 |"))
    cells = [x.strip() for x in row.strip("|").split("|")]
    # Seed 0's AUC is the mean of its three maxima, its final the mean of its last three: the same here.
    finals = [(40 + 400 + 3000) / 3, 2.0, 5.0]
    assert read_curve(tmp_path / "runs" / "ipe__Hopper-v5__s1" / "curve.csv").auc() == 2.0
    mean = sum(finals) / 3
    sd = (sum((f - mean) ** 2 for f in finals) / 2) ** 0.5
    assert cells[2] == "12,000" and cells[3] == "3"
    assert cells[4] == f"{mean:.0f} ± {sd:.0f}" == cells[6]
    iqm, low, high = stats.iqm({"ipe": finals})["ipe"]
    assert cells[5] == f"{iqm:.0f} [{low:.0f}, {high:.0f}]" and iqm == pytest.approx(mean)
    assert cells[8] == "s0 1147 / 1147, s1 2 / 2, s2 5 / 5"
    assert cells[9] == "3729.92"  # the paper's Table 1, Hopper, IPE-TD3
    single = next(line for line in text.splitlines() if line.startswith("| Hopper-v5 | single-x4 |"))
    assert "9 ± 8" not in single and "8 ± 0" in single and single.split("|")[-2].strip() == "-"
    assert "Paired comparisons" not in text  # none declared
    assert "Complete runs: 4 of 6. Not yet complete: single-x4__Hopper-v5__s1, single-x4__Hopper-v5__s2." in text
    # The guidance table of seed 0: beta median 1 (0.5-2); D_best 0.01, 0.2, 0.3, 0.01 -> median 0.105;
    # rho D_change 0, 0.1, 0.04, 0.06 -> median 0.05; doubled where D_best >= 1.5 max(rho D_change, 0.04):
    # periods 2 and 3; halved where D_best < max(...)/1.5: periods 1 and 4; b: -1, 2, 2, 1 changed twice.
    g = guidance(tmp_path / "runs" / "ipe__Hopper-v5__s0", 0.04, 2.0)
    assert g is not None
    assert (g["beta_median"], g["beta_min"], g["beta_max"]) == (1.0, 0.5, 2.0)
    assert g["d_best_median"] == pytest.approx(0.105) and g["rho_d_change_median"] == pytest.approx(0.05)
    assert (g["share_up"], g["share_down"], g["best_changes"]) == (0.5, 0.5, 2)
    assert g["share_change_active"] == pytest.approx(0.5)  # 0.1 and 0.06 exceed d_search
    assert "| Hopper-v5 | IPE-TD3 | 0 | 4 | 1 (0.5-2) | 0.105 | 0.05 | 50% | 50% | 50% | 2 of 3 |" in text


@pytest.fixture
def few_resamples(monkeypatch):
    """rliable's bootstraps with few resamples: the same code, a unit test's time."""
    monkeypatch.setattr(stats, "REPS", 300)
    monkeypatch.setattr(stats, "PROFILE_REPS", 100)
    stats.improvement.cache_clear()


def _paired_grid(tmp_path: Path) -> tuple[list[float], list[float]]:
    """Three seeds of ipe and single-x4 with one point each (AUC = final = that point), and the
    comparison ipe - single-x4 declared; the AUCs of each."""
    (tmp_path / "grid.toml").write_text(textwrap.dedent(GRID))
    (tmp_path / "analysis.toml").write_text('compare = [["ipe", "single-x4"]]\n')
    ipe, x4 = [100.0, 250.0, 90.0], [80.0, 200.0, 120.0]
    for seed in range(3):
        _run(tmp_path, f"ipe__Hopper-v5__s{seed}", [(12000, [ipe[seed], 1.0, 1.0, 1.0])])
        _run(tmp_path, f"single-x4__Hopper-v5__s{seed}", [(12000, [x4[seed]])])
    return ipe, x4


def test_the_report_pairs_the_declared_comparisons_by_seed(tmp_path, few_resamples):
    ipe, x4 = _paired_grid(tmp_path)
    written = report(tmp_path)
    assert {p.name for p in written} == {"Hopper-v5.png", "Hopper-v5-profiles.png", "Hopper-v5-improvement.png",
                                         "table.md"}
    text = (tmp_path / "table.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| Hopper-v5 | IPE-TD3 − single-x4 |")]
    assert [r.split("|")[3].strip() for r in rows] == ["AUC", "final", "AUC of the mean over learners"]
    cells = [x.strip() for x in rows[0].strip("|").split("|")]
    # Differences +20, +50, -30 (sum 40). The sums of the 8 sign flips: +-40, +-100, +-60 and 0 twice;
    # six are as far from 0 as the observed one: p = 6/8.
    d = np.array([a - b for a, b in zip(ipe, x4, strict=True)])
    assert list(d) == [20.0, 50.0, -30.0] and stats.sign_flip_p(d) == 0.75
    low, high = stats.sign_flip_interval(d)
    assert cells[3:8] == ["3", "+13", f"{low:+.0f} to {high:+.0f}", "0.750", "0.750"]  # Holm: one comparison
    assert cells[9] == "2 of 3"
    # P(IPE > TD3 x4) over the 9 pairs of runs: 100 > 80; 250 > 80, 200, 120; 90 > 80: 5 / 9.
    p = next(line for line in text.splitlines() if line.startswith("| Hopper-v5 | IPE-TD3 | single-x4 |"))
    assert p.split("|")[5].strip() == f"{5 / 9:.2f}"


def test_the_report_compares_the_first_k_evaluations_where_declared(tmp_path, few_resamples):
    (tmp_path / "grid.toml").write_text(textwrap.dedent(GRID))
    (tmp_path / "analysis.toml").write_text('compare = [["ipe", "single-x4"]]\nfirst = 2\n')
    # The last point of every ipe run is far off (a run that overspent its budget): over the first two
    # points ipe - single-x4 is +10, +20, -5 per seed; over all three 740 - 66.7, 60 - 40 and 10 - 15.
    ipe = [[100.0, 120.0, 2000.0], [50.0, 70.0, 60.0], [10.0, 10.0, 10.0]]
    x4 = [[90.0, 110.0, 0.0], [30.0, 50.0, 40.0], [15.0, 15.0, 15.0]]
    for seed in range(3):
        _run(tmp_path, f"ipe__Hopper-v5__s{seed}",
             [(4000 * (k + 1), [v, 1.0, 1.0, 1.0]) for k, v in enumerate(ipe[seed])])
        _run(tmp_path, f"single-x4__Hopper-v5__s{seed}", [(4000 * (k + 1), [v]) for k, v in enumerate(x4[seed])])
    report(tmp_path)
    text = (tmp_path / "table.md").read_text()
    rows = {r.split("|")[3].strip(): [x.strip() for x in r.strip("|").split("|")]
            for r in text.splitlines() if r.startswith("| Hopper-v5 | IPE-TD3 − single-x4 |")}
    assert list(rows) == ["AUC", "final", "AUC of the mean over learners", "AUC of the first 2 evaluations"]
    assert rows["AUC of the first 2 evaluations"][4] == f"{(10 + 20 - 5) / 3:+.0f}"  # +8
    assert rows["AUC"][4] == f"{((2220 - 200) / 3 + 20 - 5) / 3:+.0f}"  # +229
    assert rows["AUC of the first 2 evaluations"][7] == "-"  # secondary: no Holm correction
    (tmp_path / "analysis.toml").write_text('compare = [["ipe", "single-x4"]]\nfirst = 0\n')
    with pytest.raises(GridError, match="first is a number of evaluations"):
        report(tmp_path)


def test_the_report_rebuilds_the_same_files(tmp_path, few_resamples):
    _paired_grid(tmp_path)
    report(tmp_path)
    names = ("table.md", "Hopper-v5.png", "Hopper-v5-profiles.png", "Hopper-v5-improvement.png")
    first = {n: (tmp_path / n).read_bytes() for n in names}
    report(tmp_path)
    assert all((tmp_path / n).read_bytes() == b for n, b in first.items())


@pytest.mark.slow  # the committed grid's report at its full resamples: about a minute
def test_the_committed_report_is_what_its_files_rebuild(tmp_path):
    """results/hopper-100k's table and plots are exactly what `python -m experiments report` makes of the
    committed runs: a new run committed without its report, or a report that depends on anything but
    the files, fails here."""
    import shutil

    src = Path(__file__).resolve().parent.parent / "results" / "hopper-100k"
    dst = tmp_path / "hopper-100k"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("checkpoints", "*.log", "local.out", "attempts"))
    written = report(dst)
    assert {p.name for p in written} == {"table.md", "Hopper-v5.png", "Hopper-v5-profiles.png",
                                         "Hopper-v5-improvement.png"}
    for p in written:
        assert p.read_bytes() == (src / p.name).read_bytes(), f"{p.name} differs from the committed one"


def test_the_committed_pairing_is_what_audit_rebuilds_and_every_logged_phi_init_is_the_recomputed_one(tmp_path):
    """results/hopper-100k/pairing.md is what `python -m experiments audit` makes of the committed runs; a run
    that logged its phi^init logged the one its config gives, and the runs of a seed share one."""
    import shutil

    from experiments.audit import audit

    src = Path(__file__).resolve().parent.parent / "results" / "hopper-100k"
    dst = tmp_path / "hopper-100k"
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("checkpoints", "*.log", "local.out", "attempts"))
    out = audit(dst)
    assert out.read_bytes() == (src / "pairing.md").read_bytes()
    rows = [line.split(" | ") for line in out.read_text().splitlines() if line.startswith("| ") and "`" in line]
    logged = [r for r in rows if r[3] != "-"]
    assert len(logged) >= 6 and all(r[3] == r[2] for r in logged), logged
    assert out.read_text().rstrip().endswith("Every seed's runs share one φ^init.")


@pytest.mark.skipif(not os.path.exists("/proc/self/autogroup"), reason="a kernel without autogroup scheduling")
def test_a_runs_session_keeps_the_runners_nice_value():
    """`nice -n 19 python -m experiments run`: each run starts a session of its own, which with autogroup
    scheduling is a scheduling group of its own; it takes the runner's nice, not the new group's 0."""
    code = ("import os, subprocess\n"
            "from experiments.runner import _die_with_parent\n"
            "print(os.nice(7))\n"  # the runner's nice: 7 more than this test's own (0 unless run under nice)
            "print(subprocess.run(['cat', '/proc/self/autogroup'], preexec_fn=_die_with_parent,\n"
            "                     capture_output=True, text=True, check=True).stdout.strip())\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).parents[1], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    runner_nice, group = out.stdout.strip().splitlines()
    assert int(runner_nice) >= 7 and group.split()[-2:] == ["nice", runner_nice], out.stdout  # not the new group's 0


@pytest.mark.parametrize("change, says", [
    (("objective = \"auc\"", "objective = \"best\""), "objective must be"),
    (("seed = { low = 0, high = 5 }", ""), "[space] is empty"),
    (("[[enqueue]]\nseed = 0", "[[enqueue]]\nrho = 2.0"), "[[enqueue]] sets rho"),
    (("env-steps = 3000", "env-stepz = 3000"), "its flags are refused"),
    (("grace_s = 3", "grace_s = 1"), "heartbeat_s must be"),
])
def test_a_bad_study_file_is_one_clear_error(tmp_path, change, says):
    from test_integration_tune import STUDY

    from experiments.tune import load_study

    good = STUDY.format(url="sqlite:///x.db")
    path = tmp_path / "study.toml"
    path.write_text(good)
    assert load_study(path).trials == 4
    path.write_text(good.replace(*change, 1))
    with pytest.raises(GridError, match=re.escape(says)):
        load_study(path)


@pytest.mark.parametrize("extra, code, says", [
    (["--partition", "batch"], 2, "unrecognized arguments: --partition batch"),  # Slurm flags need --slurm
    (["--slurm", "--rho", "3"], 2, "not ipe-slurm flags: --rho 3"),  # a run's flag belongs to the study
    (["--slurm", "--nodes", "0"], 2, "--nodes must be >= 1"),
])
def test_bad_slurm_flags_of_a_study_are_one_clear_error_before_anything_runs(tmp_path, extra, code, says):
    from test_integration_tune import STUDY

    study = tmp_path / "study.toml"
    study.write_text(STUDY.format(url=f"sqlite:///{tmp_path}/x.db"))
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "sbatch").write_text("#!/bin/sh\nexit 1\n")  # found on the PATH; never run: refused before
    (fake / "sbatch").chmod(0o755)
    p = subprocess.run([sys.executable, "-m", "experiments", "tune", str(study), "--out", str(tmp_path / "out"),
                        *extra], cwd=ROOT, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PATH": f"{fake}:{os.environ['PATH']}"})
    assert p.returncode == code and says in p.stderr, p.stderr
    assert not (tmp_path / "x.db").exists()  # no study was made
