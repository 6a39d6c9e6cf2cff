"""bench/floor.py: the multiply-add count of one update, by hand and against what autograd runs
(FlopCounterMode), and its quick run writing a row per algorithm. No timing is asserted."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest
from conftest import PY, ROOT

if str(ROOT) not in sys.path:  # bench is a folder of the checkout, not an installed package
    sys.path.insert(0, str(ROOT))

from bench.floor import (  # noqa: E402
    CASES,
    FORWARD,
    INPUT_GRAD,
    WEIGHT_GRAD,
    Mix,
    case_macs,
    counted_flop,
    run_config,
    update_macs,
)
from proto.envspec import dims_of  # noqa: E402


def test_td3_count_at_the_papers_shapes_by_hand():
    # Hopper-v5: obs 11, act 3; TD3 400-300, B = 100, d = 2. MACs per row of the batch:
    #   pi (11->400->300->3):     11*400 + 400*300 + 300*3 = 4,400 + 120,000 + 900   = 125,300
    #   each Q (14->400->300->1): 14*400 + 400*300 + 300*1 = 5,600 + 120,000 + 300   = 125,900
    #   without the first layer (no input gradient there): pi 120,900, Q 120,300
    # Critic step, every update (the batched critic's forward computes the 1-wide output layer
    # elementwise, so each twin's products there are 14->400->300 only: 125,600; 120,000 without layer 1):
    #   target pi'(s') forward                          125,300
    #   target Q1', Q2' forward                  2 x 125,600 = 251,200
    #   Q1, Q2 forward                           2 x 125,600 = 251,200
    #   Q1, Q2 weight gradients                  2 x 125,600 = 251,200
    #   Q1, Q2 input gradients (layer 2)         2 x 120,000 = 240,000
    #   = 1,118,900 per row, x 100 = 111,890,000
    # Policy step, every 2nd update (guided: pi^b runs; Q1 alone, its weights get no gradient):
    #   pi^b(s) forward 125,300; pi(s) forward 125,300; Q1(s, pi(s)) forward 125,900
    #   Q1 input gradients, every layer (a = pi(s) needs one)   125,900
    #   pi weight gradients 125,300; pi input gradients (layers 2, 3) 120,900
    #   = 748,600 per row, x 100 = 74,860,000
    # Mean per update: 111,890,000 + 74,860,000 / 2 = 149,320,000.
    c = update_macs("td3", 11, 3, (400, 300), 100, policy_delay=2)
    assert c.cycle == 2 and c.cycle_macs == 2 * 111_890_000 + 74_860_000
    assert c.macs == 149_320_000 and c.flop == 298_640_000
    critic = sum(p.macs for p in c.products if p.part.startswith("critic step"))
    assert critic == 2 * 111_890_000
    assert sum(c.parts.values()) == c.macs and sum(c.kinds.values()) == c.macs
    # forwards: target pi', Q1', Q2', then Q1, Q2 every update; pi^b, pi, Q1 every 2nd
    assert c.kinds[FORWARD] == 100 * (125_300 + 2 * 251_200 + (2 * 125_300 + 125_900) / 2)
    # The same count from the config's presets and the case's shapes.
    assert case_macs(CASES["td3"]).macs == 149_320_000
    # Unguided: no pi^b forward.
    assert update_macs("td3", 11, 3, (400, 300), 100, guided=False).macs == 149_320_000 - 100 * 125_300 / 2


def test_cases_are_the_papers_networks_and_shapes():
    want = {"td3": ((400, 300), 100), "sac-v1": ((256, 256), 256), "sac-v2": ((256, 256), 256),
            "dqn": ((64, 64), 128)}
    for name, (hidden, batch) in want.items():
        cfg = run_config(CASES[name])
        assert (tuple(cfg.hidden), cfg.batch_size) == (hidden, batch), name
        assert dims_of(CASES[name].env) == CASES[name].dims, name
    assert run_config(CASES["sac-v2"]).sac_variant == "v2" and run_config(CASES["td3"]).policy_delay == 2


@pytest.mark.parametrize("name", list(CASES))
def test_count_is_what_autograd_runs(name):
    """FlopCounterMode over real updates (each update of one cycle: TD3's critic-only update, then the
    one with the policy step) counts the same matrix FLOP as 2 x the shape count."""
    case = CASES[name]
    count = case_macs(case)
    per_update = [sum(u.values()) for u in counted_flop(case)]
    assert len(per_update) == count.cycle
    assert sum(per_update) == 2 * count.cycle_macs
    if name == "td3":
        critic = sum(p.macs for p in count.products if p.part.startswith("critic step")) // count.cycle
        assert per_update == [2 * critic, 2 * count.cycle_macs - 2 * critic]


@pytest.mark.parametrize("name", list(CASES))
def test_count_follows_other_shapes(name):
    """The count is a function of the shapes: three hidden layers, an odd batch, TD3 with d = 3."""
    case = CASES[name]
    cfg = run_config(case, hidden=(24, 16, 8), policy_delay=3)
    count = update_macs(name, case.dims.obs_dim, case.out_dim, cfg.hidden, 7, cfg.policy_delay)
    per_update = counted_flop(case, cfg, batch=7)
    assert len(per_update) == (3 if name == "td3" else 1)
    assert sum(sum(u.values()) for u in per_update) == 2 * count.cycle_macs


def test_mix_runs_each_product_with_its_shapes():
    count = case_macs(CASES["td3"])
    mix = Mix(count)
    assert len(mix.calls) == len(count.products)
    for (f, args), p in zip(mix.calls, count.products, strict=True):
        m, k, n = p.mkn
        assert f(*args).shape == (m, n) and m * k * n == p.macs
    kinds = {p.kind for p in count.products}
    assert kinds == {FORWARD, INPUT_GRAD, WEIGHT_GRAD}
    mix.run(1)


def test_unknown_algorithm():
    with pytest.raises(ValueError, match="unknown algorithm"):
        update_macs("ppo", 3, 1, (8,), 4)


def test_quick_run_writes_a_row_per_algorithm(tmp_path):
    md_path, raw = tmp_path / "FLOOR.md", tmp_path / "floor.json"
    p = subprocess.run([PY, "-m", "bench.floor", "--quick", "--out", str(md_path), "--json-out", str(raw)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-4000:]
    md, res = md_path.read_text(), json.loads(raw.read_text())
    assert md == p.stdout
    assert "Goal: update time / floor ≤ 1.3 for TD3 and SAC." in md
    assert "What is counted" in md and "torch 2" in md and "1 thread" in md and "python -m bench.floor --quick" in md
    assert set(res["cases"]) == set(CASES)
    assert md.count("Where the time goes") == len(CASES)
    for name, c in res["cases"].items():
        assert md.count(f"| {name} | ") == 1
        shares = c["profile"]
        assert set(shares) >= {"matrix products", "Adam and the target lerp"} and sum(shares.values()) <= 1.0001
        assert shares["matrix products"] > 0  # every update multiplies matrices
        assert c["flop_counter"]["flop"] == c["flop"] == 2 * c["macs"]
        for clock in ("cpu", "wall"):
            s = c["summary"][clock]
            for key in ("mix_gflops", "largest_gflops", "floor_ms", "update_ms", "ratio", "b1_ms"):
                assert math.isfinite(s[key]) and s[key] > 0, (name, clock, key)
