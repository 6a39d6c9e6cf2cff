"""The floor of one update: its matrix products at this core's GEMM rate, against the update's time.

    python -m bench.floor            (~1.5 min on 2 cores; writes bench/FLOOR.md and bench/floor.json)
    python -m bench.floor --quick    (seconds: checks that every row runs)

For TD3, SAC (the paper's v1, and v2) and DQN at the paper's networks and batch sizes (proto/config.py
PRESETS), on one thread:

1. `update_macs`: the multiply-adds of one update, counted from the network shapes alone (never from
   module objects, so the count stands if the networks' code is restructured), as the list of the
   matrix products the update's code runs (learner/td3.py, sac.py, dqn.py). FLOP = 2 x MAC.
2. The GEMM rate of this core: plain torch.mm of the update's largest product, and the update's own
   mix of products (every layer's forward, input- and weight-gradient product, with its shapes and
   layouts) timed as plain addmm / mm calls. The floor is FLOP / mix rate.
3. The real `update()` (built as the learner builds it, on random batches built once, guided with a
   reference policy set, beta = 1), at the paper's batch size and at B = 1 (what does not shrink with B:
   per-operation overhead, and the work that scales with the parameter count).
4. The ratio update time / floor.

The measurements alternate in rounds (every case's four, in a rotating order), so that the
machine's noise falls on all of them alike; every figure is a median over the rounds. A cross-check
runs each algorithm's real updates under torch.utils.flop_counter.FlopCounterMode (what autograd
actually runs) and compares its FLOP with the count.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import tyro

from bench.learner import ROOT, steal_seconds
from learner.algorithm import Algorithm, build_algorithm
from learner.device import configure_torch
from learner.nets import Batch
from proto import RunConfig
from proto.config import preset_values
from proto.envspec import EnvDims
from proto.runinfo import commit_of

GOAL_RATIO = 1.3
GOAL_CASES = ("td3", "sac-v1", "sac-v2")  # the goal is for TD3 and SAC; DQN's nets are too small for GEMM to lead

FORWARD, INPUT_GRAD, WEIGHT_GRAD = "forward", "input gradient", "weight gradient"


# --- 1. the count ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """One algorithm as the paper runs it: its --algo, --sac-variant and env (whose shapes it takes)."""

    name: str
    algo: str
    sac_variant: str
    env: str
    dims: EnvDims

    @property
    def out_dim(self) -> int:
        """The policy's action dimension (TD3, SAC) or the Q net's action count (DQN)."""
        return self.dims.n_actions if self.algo == "dqn" else self.dims.act_dim


CASES: dict[str, Case] = {c.name: c for c in (
    Case("td3", "td3", "v1", "Hopper-v5", EnvDims(11, 3, 0)),
    Case("sac-v1", "sac", "v1", "Hopper-v5", EnvDims(11, 3, 0)),
    Case("sac-v2", "sac", "v2", "Hopper-v5", EnvDims(11, 3, 0)),
    Case("dqn", "dqn", "v1", "CartPole-v1", EnvDims(4, 1, 2)),
)}
TITLES = {"td3": "TD3", "sac-v1": "SAC v1 (the paper's, with V)", "sac-v2": "SAC v2 (twin Q targets, learned alpha)",
          "dqn": "DQN (double DQN target)"}


def run_config(case: Case, **overrides: Any) -> RunConfig:
    """The run configuration of `case`: RunConfig's defaults under the presets of an IPE run on its env."""
    values = {k: v for k, v in preset_values(case.algo, "ipe", case.env).items() if k != "env"}
    values.update(overrides)
    return RunConfig(algo=case.algo, env=case.env, sac_variant=case.sac_variant, run="floor",  # type: ignore[arg-type]
                     **values)


@dataclass(frozen=True)
class Product:
    """One matrix product of an update: a Linear layer [fan_in -> fan_out] on `rows` rows."""

    part: str  # which piece of the update (the breakdown's row)
    net: str  # whose weights ("critic.q1", "actor_t", ...)
    layer: int
    kind: str  # FORWARD, INPUT_GRAD or WEIGHT_GRAD
    rows: int
    fan_in: int
    fan_out: int

    @property
    def macs(self) -> int:
        return self.rows * self.fan_in * self.fan_out

    @property
    def mkn(self) -> tuple[int, int, int]:
        """[m x k] . [k x n] as autograd runs it: y = x W^T, dx = dy W, dW = dy^T x."""
        if self.kind == FORWARD:
            return self.rows, self.fan_in, self.fan_out
        if self.kind == INPUT_GRAD:
            return self.rows, self.fan_out, self.fan_in
        return self.fan_out, self.rows, self.fan_in

    @property
    def shape(self) -> str:
        m, k, n = self.mkn
        return f"[{m}x{k}]·[{k}x{n}]"


@dataclass(frozen=True)
class MacCount:
    """The products of `cycle` consecutive updates (TD3: d, the policy step's period; else 1)."""

    products: tuple[Product, ...]
    cycle: int

    @property
    def cycle_macs(self) -> int:
        return sum(p.macs for p in self.products)

    @property
    def macs(self) -> float:
        """Mean multiply-adds per update."""
        return self.cycle_macs / self.cycle

    @property
    def flop(self) -> float:
        return 2 * self.macs

    def _by(self, key: Callable[[Product], str]) -> dict[str, float]:
        out: dict[str, float] = {}
        for p in self.products:
            out[key(p)] = out.get(key(p), 0) + p.macs / self.cycle
        return out

    @property
    def parts(self) -> dict[str, float]:
        """Mean MACs per update of each part, in the update's order."""
        return self._by(lambda p: p.part)

    @property
    def kinds(self) -> dict[str, float]:
        return self._by(lambda p: p.kind)


def _layers(inp: int, hidden: Sequence[int], out: int) -> list[tuple[int, int]]:
    dims = [inp, *hidden, out]
    return list(zip(dims[:-1], dims[1:], strict=False))


class _Products:
    def __init__(self, rows: int):
        self.rows = rows
        self.out: list[Product] = []

    def forward(self, part: str, net: str, layers: list[tuple[int, int]]) -> None:
        for i, (a, b) in enumerate(layers):
            self.out.append(Product(part, net, i, FORWARD, self.rows, a, b))

    def backward(self, part: str, net: str, layers: list[tuple[int, int]], first_input: bool, weights: bool) -> None:
        """Last layer first, as autograd goes. `first_input`: the net's input needs a gradient (it is a
        differentiable action, not a batch tensor). `weights`: the net's weights get gradients (not so
        where backward(inputs=...) names another net's parameters only)."""
        for i, (a, b) in reversed(list(enumerate(layers))):
            if i > 0 or first_input:
                self.out.append(Product(part, net, i, INPUT_GRAD, self.rows, a, b))
            if weights:
                self.out.append(Product(part, net, i, WEIGHT_GRAD, self.rows, a, b))


def update_macs(algo: str, obs_dim: int, act_dim: int, hidden: Sequence[int], batch: int, policy_delay: int = 2,
                guided: bool = True, batched_critic: bool = True) -> MacCount:
    """The matrix products of one update of `algo` ("td3", "sac-v1", "sac-v2", "dqn"), from the shapes.

    `act_dim`: the action dimension (TD3, SAC) or the number of actions (DQN: the Q net's outputs).
    `guided`: a non-best learner's update, which also runs the reference network forward.
    `batched_critic`: the twin critics as learner.nets.TwinCritic (the default), whose forward computes
    the 1-wide output layer elementwise (a multiply and a sum), so that layer is no matrix product
    there (TwinCritic.first, TD3's Q1 alone, keeps it a product).
    The products follow each update's code (learner/td3.py, sac.py, dqn.py), named in the comments.
    """
    b = _Products(batch)
    q1_alone = _layers(obs_dim + act_dim, hidden, 1)  # one twin, on cat(s, a), as TwinCritic.first runs it
    q = q1_alone[:-1] if batched_critic else q1_alone  # each twin as the critic's forward runs it
    twins = ("q1", "q2")
    if algo == "td3":
        actor = _layers(obs_dim, hidden, act_dim)
        for _ in range(policy_delay):
            # td3_target: pi'(s') and both Q'(s', a') under no_grad.
            b.forward("critic step: target pi'(s'), Q1', Q2' (no grad)", "actor_t", actor)
            for j in twins:
                b.forward("critic step: target pi'(s'), Q1', Q2' (no grad)", f"critic_t.{j}", q)
            for j in twins:
                b.forward("critic step: Q1, Q2 forward", f"critic.{j}", q)
            # critic_loss.backward(): every weight; the input cat(s, a) is batch data.
            for j in twins:
                b.backward("critic step: Q1, Q2 backward", f"critic.{j}", q, first_input=False, weights=True)
        if guided:
            b.forward("policy step: pi^b(s) (no grad)", "ref", actor)
        # ipe_policy_loss: pi(s) and Q1(s, pi(s)) alone (critic.first): eq. (6) has no Q2.
        b.forward("policy step: pi(s), Q1(s, pi(s)) forward", "actor", actor)
        b.forward("policy step: pi(s), Q1(s, pi(s)) forward", "critic.q1", q1_alone)
        # actor_loss.backward(inputs=actor params): Q1 passes the gradient to a = pi(s) (through its
        # first layer too), but its weights get none.
        b.backward("policy step: Q1 backward, input gradients only", "critic.q1", q1_alone, first_input=True,
                   weights=False)
        b.backward("policy step: pi backward", "actor", actor, first_input=False, weights=True)
        return MacCount(tuple(b.out), policy_delay)
    if algo in ("sac-v1", "sac-v2"):
        pol = _layers(obs_dim, hidden, 2 * act_dim)  # mean and log std
        if algo == "sac-v1":
            v = _layers(obs_dim, hidden, 1)
            b.forward("V'(s') (no grad)", "value_t", v)  # sac_q_target
            b.forward("pi(s), Q1, Q2 at (s, a~pi) forward", "policy", pol)  # _sample_min_q
            for j in twins:
                b.forward("pi(s), Q1, Q2 at (s, a~pi) forward", f"critic.{j}", q)
            b.forward("V(s) forward", "value", v)
            for j in twins:
                b.forward("Q1, Q2 at (s, a) forward", f"critic.{j}", q)  # sac_q_loss
            if guided:
                b.forward("pi^b(s) (no grad)", "ref", pol)
            # (value_loss + q_loss).backward(inputs=V and Q params): V's target is detached.
            b.backward("V backward", "value", v, first_input=False, weights=True)
            for j in twins:
                b.backward("Q1, Q2 backward", f"critic.{j}", q, first_input=False, weights=True)
        else:
            b.forward("target pi(s'), Q1', Q2' (no grad)", "policy", pol)  # sac2_q_target
            for j in twins:
                b.forward("target pi(s'), Q1', Q2' (no grad)", f"critic_t.{j}", q)
            for j in twins:
                b.forward("Q1, Q2 at (s, a) forward", f"critic.{j}", q)  # sac_q_loss
            if guided:
                b.forward("pi^b(s) (no grad)", "ref", pol)
            b.forward("pi(s), Q1, Q2 at (s, a~pi) forward", "policy", pol)  # sac2_policy_loss
            for j in twins:
                b.forward("pi(s), Q1, Q2 at (s, a~pi) forward", f"critic.{j}", q)
            # (q_loss + alpha_loss).backward(inputs=Q params, log alpha): log pi is detached there.
            for j in twins:
                b.backward("Q1, Q2 backward", f"critic.{j}", q, first_input=False, weights=True)
        # policy_loss.backward(inputs=policy params): min(Q1, Q2) sends a gradient into both twins,
        # down to a (their first layer's input), without their weight gradients.
        for j in twins:
            b.backward("policy backward: Q1, Q2 input gradients only", f"critic.{j}", q, first_input=True,
                       weights=False)
        b.backward("policy backward: pi", "policy", pol, first_input=False, weights=True)
        return MacCount(tuple(b.out), 1)
    if algo == "dqn":
        qn = _layers(obs_dim, hidden, act_dim)
        # double_dqn_target: the online net picks a', the target net values it.
        b.forward("target Q(s'), Q'(s') (no grad)", "q", qn)
        b.forward("target Q(s'), Q'(s') (no grad)", "q_t", qn)
        if guided:
            b.forward("Q^b(s) (no grad)", "ref", qn)
        b.forward("Q(s) forward", "q", qn)
        b.backward("Q backward", "q", qn, first_input=False, weights=True)
        return MacCount(tuple(b.out), 1)
    raise ValueError(f"unknown algorithm {algo!r} ({', '.join(CASES)})")


def case_macs(case: Case, cfg: RunConfig | None = None, batch: int | None = None) -> MacCount:
    cfg = cfg or run_config(case)
    return update_macs(case.name, case.dims.obs_dim, case.out_dim, cfg.hidden, batch or cfg.batch_size,
                       cfg.policy_delay)


# --- the real update ------------------------------------------------------------------------------
def build(case: Case, batch: int, cfg: RunConfig | None = None, n_batches: int = 16,
          seed: int = 0) -> tuple[Algorithm, list[Batch], int]:
    """The learner's algorithm for `case` (learner 0's way: build_algorithm), its reference policy set
    to a perturbed copy of its own (so the IPE term is not zero), and random batches built once.
    Returns (algorithm, batches, cycle): `cycle` updates make whole policy-step periods."""
    cfg = dataclasses.replace(cfg or run_config(case), batch_size=batch)
    algo = build_algorithm(cfg, case.dims, torch.device("cpu"), noise_seed=seed + 1)
    g = torch.Generator().manual_seed(seed)
    algo.set_reference({k: v + 0.05 * torch.randn(v.shape, generator=g) for k, v in algo.policy_params().items()})
    obs_dim = case.dims.obs_dim

    def one() -> Batch:
        if case.algo == "dqn":
            action = torch.randint(0, case.dims.n_actions, (batch, 1), generator=g).float()
        else:
            action = torch.rand(batch, case.dims.act_dim, generator=g) * 2 - 1
        return Batch(torch.randn(batch, obs_dim, generator=g), action, torch.randn(batch, generator=g),
                     torch.randn(batch, obs_dim, generator=g), (torch.rand(batch, generator=g) < 0.01).float())

    cycle = cfg.policy_delay if case.algo == "td3" else 1
    return algo, [one() for _ in range(n_batches)], cycle


def counted_flop(case: Case, cfg: RunConfig | None = None, batch: int | None = None) -> list[dict[str, int]]:
    """FLOP per op of each update of one cycle of a fresh algorithm, as FlopCounterMode sees autograd
    run them (TD3: [critic-only update, update with the policy step])."""
    from torch.utils.flop_counter import FlopCounterMode

    cfg = cfg or run_config(case)
    algo, batches, cycle = build(case, batch or cfg.batch_size, cfg)
    out = []
    for i in range(cycle):
        with FlopCounterMode(display=False) as fc:
            algo.update(batches[i], 1.0, True)
        out.append({str(op): int(n) for op, n in fc.get_flop_counts().get("Global", {}).items()})
    return out


# --- 2. the GEMM rate -----------------------------------------------------------------------------
_Call = tuple[Callable[..., torch.Tensor], tuple[torch.Tensor, ...]]


class Mix:
    """The update's products as plain calls: addmm(b, x, W^T) forward, dy.mm(W) and dy^T.mm(x) backward
    (the layouts autograd's addmm backward uses). The weights are one tensor per (net, layer), as the
    update's are; every product has its own activations and gradients."""

    def __init__(self, count: MacCount, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        weights: dict[tuple[str, int], torch.Tensor] = {}
        self.calls: list[_Call] = []
        self.cycle = count.cycle

        def rnd(*shape: int) -> torch.Tensor:
            return torch.randn(*shape, generator=g)

        for p in count.products:
            key = (p.net, p.layer)
            if key not in weights:
                weights[key] = rnd(p.fan_out, p.fan_in) / math.sqrt(p.fan_in)
            w = weights[key]
            if p.kind == FORWARD:
                self.calls.append((torch.addmm, (rnd(p.fan_out), rnd(p.rows, p.fan_in), w.t())))
            elif p.kind == INPUT_GRAD:
                self.calls.append((torch.mm, (rnd(p.rows, p.fan_out), w)))
            else:
                self.calls.append((torch.mm, (rnd(p.rows, p.fan_out).t(), rnd(p.rows, p.fan_in))))

    def run(self, cycles: int) -> None:
        """Every product once per update, back to back, for `cycles` x cycle updates."""
        calls = self.calls
        for _ in range(cycles):
            for f, args in calls:
                f(*args)


def largest(count: MacCount) -> Product:
    """The update's largest product (its forward orientation where several tie)."""
    return max(count.products, key=lambda p: (p.macs, p.kind == FORWARD))


class PlainMM:
    """torch.mm of one shape on contiguous operands."""

    def __init__(self, m: int, k: int, n: int, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.a, self.b = torch.randn(m, k, generator=g), torch.randn(k, n, generator=g)

    def run(self, reps: int) -> None:
        a, b = self.a, self.b
        for _ in range(reps):
            torch.mm(a, b)


# --- 3. measurement in rounds ---------------------------------------------------------------------
class Timed:
    """One measurement: `fn(n)` runs n items (a multiple of `unit`), each `per_item` of the figure's
    unit (the mix: a cycle of d updates). Every window records both clocks, per unit: wall time and
    this thread's CPU time, which leaves out the time the OS gave the core to other processes (on a
    loaded machine the wall clock also counts their turns)."""

    def __init__(self, fn: Callable[[int], None], unit: int = 1, per_item: int = 1):
        self.fn, self.unit, self.per_item, self.n = fn, unit, per_item, unit
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def _window(self, n: int) -> tuple[float, float]:
        t0, c0 = time.perf_counter(), time.thread_time()
        self.fn(n)
        c1, t1 = time.thread_time(), time.perf_counter()
        return (t1 - t0) / (n * self.per_item), (c1 - c0) / (n * self.per_item)

    def warm(self, seconds: float, window: float) -> None:
        """Run for about `seconds` (allocator, optimiser state, caches), then size the window."""
        t0 = time.perf_counter()
        per = self._window(self.unit)[0]
        while time.perf_counter() - t0 < seconds:
            per = self._window(self.unit)[0]
        self.n = max(self.unit, math.ceil(window / (per * self.per_item) / self.unit) * self.unit)

    def measure(self) -> None:
        wall, cpu = self._window(self.n)
        self.wall.append(wall)
        self.cpu.append(cpu)


def _updates(algo: Algorithm, batches: list[Batch]) -> Callable[[int], None]:
    def run(n: int) -> None:
        for i in range(n):
            algo.update(batches[i % len(batches)], 1.0, True)
    return run


@dataclass
class FloorConfig:
    quick: bool = False
    """Tiny configuration (2 rounds of ~10 ms windows): checks that every row runs; its figures mean little."""
    out: Path = ROOT / "bench" / "FLOOR.md"
    """Where the Markdown goes (also printed)."""
    json_out: Path | None = ROOT / "bench" / "floor.json"
    """Every sample of every measurement (none: not written)."""
    rounds: int = 21
    """Rounds of measurements (an odd count gives plain medians)."""
    seconds: float = 0.2
    """The window of each measurement in each round."""
    warmup: float = 0.5
    """Seconds of warm-up of each measurement before the rounds."""
    cases: tuple[str, ...] = tuple(CASES)
    """Which algorithms (td3 sac-v1 sac-v2 dqn)."""

    def __post_init__(self) -> None:
        if self.quick:
            self.rounds, self.seconds, self.warmup = 2, 0.01, 0.02
        unknown = [c for c in self.cases if c not in CASES]
        if unknown:
            raise ValueError(f"unknown case(s) {unknown} ({', '.join(CASES)})")


MEASUREMENTS = ("mix", "largest", "update", "b1")


def measure_case(case: Case, cfg: FloorConfig, log: Callable[[str], None]) -> tuple[dict, dict[str, Timed]]:
    rc = run_config(case)
    count = case_macs(case, rc)
    algo, batches, cycle = build(case, rc.batch_size, rc)
    algo1, batches1, _ = build(case, 1, rc)
    big = largest(count)
    timed = {"mix": Timed(Mix(count).run, per_item=count.cycle), "largest": Timed(PlainMM(*big.mkn).run),
             "update": Timed(_updates(algo, batches), cycle), "b1": Timed(_updates(algo1, batches1), cycle)}
    for t in timed.values():
        t.warm(cfg.warmup, cfg.seconds)
    flops = counted_flop(case, rc)
    profile_shares = profile_update(algo, batches, cycle, 2 if cfg.quick else 25)
    info: dict[str, Any] = {
            "env": case.env, "obs_dim": case.dims.obs_dim, "act_dim": case.out_dim, "hidden": list(rc.hidden),
            "batch_size": rc.batch_size, "policy_delay": rc.policy_delay if case.algo == "td3" else None,
            "cycle": count.cycle, "macs": count.macs, "flop": count.flop, "parts": count.parts, "kinds": count.kinds,
            "products": [dataclasses.asdict(p) | {"shape": p.shape} for p in count.products],
            "largest": {"shape": big.shape, "macs": big.macs},
            "flop_counter": {"per_update": flops, "flop": sum(sum(u.values()) for u in flops) / len(flops)},
            "window_items": {k: t.n for k, t in timed.items()}, "profile": profile_shares}
    log(f"{case.name}: {count.macs / 1e6:.3f} M MACs per update; FlopCounterMode "
        f"{info['flop_counter']['flop'] / 1e6:.3f} M FLOP against 2 x MAC = {count.flop / 1e6:.3f} M")
    return info, timed


# What the profile's ops are, for "where the time goes": torch.profiler's self CPU time per op, grouped.
PROFILE_GROUPS = {
    "matrix products": ("aten::addmm", "aten::mm", "aten::bmm", "aten::baddbmm"),
    "Adam and the target lerp": ("aten::_fused_adam_", "aten::lerp_", "aten::_foreach_lerp_"),
}
PROFILE_OTHER_OPS = "elementwise, reductions, copies, views"
PROFILE_REST = "autograd engine, Python, dispatch"


def profile_update(algo: Algorithm, batches: list[Batch], cycle: int, cycles: int) -> dict[str, float]:
    """Shares of one update's time by kind of work, from torch.profiler over `cycles` cycles: the matrix
    products, Adam and the lerp, the other aten ops (their self CPU time), and the rest (the
    profiled wall time no aten op accounts for: the autograd engine's bookkeeping, Python, dispatch).
    The profiler slows small ops more than big ones, so the shares lean towards the rest."""
    from torch.profiler import ProfilerActivity, profile

    run = _updates(algo, batches)
    run(cycle)  # warm
    t0 = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run(cycle * cycles)
    wall = time.perf_counter() - t0
    groups = dict.fromkeys([*PROFILE_GROUPS, PROFILE_OTHER_OPS], 0.0)
    for ev in prof.key_averages():
        if not ev.key.startswith("aten::"):
            continue  # annotations (Optimizer.step, autograd::engine...): their self time is the rest
        group = next((g for g, ops in PROFILE_GROUPS.items() if ev.key in ops), PROFILE_OTHER_OPS)
        groups[group] += ev.self_cpu_time_total / 1e6
    groups[PROFILE_REST] = max(wall - sum(groups.values()), 0.0)
    return {k: v / wall for k, v in groups.items()}


def _quartiles(xs: list[float]) -> list[float]:
    if len(xs) < 2:
        return [xs[0], xs[0]]
    q = statistics.quantiles(xs, n=4)
    return [q[0], q[2]]


def summarise(info: dict, timed: dict[str, Timed], clock: str) -> dict:
    """Medians over the rounds of one clock ("cpu" or "wall"), with interquartile ranges."""
    flop, big = info["flop"], 2 * info["largest"]["macs"]
    series = {"mix_gflops": [flop / s / 1e9 for s in getattr(timed["mix"], clock)],
              "largest_gflops": [big / s / 1e9 for s in getattr(timed["largest"], clock)],
              "update_ms": [1e3 * s for s in getattr(timed["update"], clock)],
              "b1_ms": [1e3 * s for s in getattr(timed["b1"], clock)]}
    med = {k: statistics.median(v) for k, v in series.items()}
    floor_ms = flop / med["mix_gflops"] / 1e6
    return {**med, "floor_ms": floor_ms, "floor_at_largest_ms": flop / med["largest_gflops"] / 1e6,
            "ratio": med["update_ms"] / floor_ms, "update_gflops": flop / med["update_ms"] / 1e6,
            "quartiles": {k: _quartiles(v) for k, v in series.items()}, "samples": series}


# --- 4. the report --------------------------------------------------------------------------------
COUNTED = """\
**What is counted.** Every matrix product of one update, read off its code (learner/td3.py, sac.py,
dqn.py): for a Linear layer [in→out] on B rows, the forward product is B·in·out multiply-adds
(addmm), and the backward pass adds the input gradient dy·W (B·in·out; none for a net's first layer
when its input is batch data, which needs no gradient) and the weight gradient dyᵀ·x (B·in·out; none
where backward(inputs=...) names other parameters: the critic in the policy steps of TD3 and SAC,
which pass the gradient through Q to the action only). Forwards under no_grad (targets, the
reference policy π^b of a guided update) count once. TD3's policy step runs Q1 alone (eq. 6 has no
Q2); SAC's runs both twins, forward and (through min(Q1, Q2)) backward. The twin critics count as two
networks whether the code runs them as two MLPs or as one batched network (learner/nets.py
TwinCritic: one bmm of [2, B, in]·[2, in, out] is the multiply-adds of two mm), except the 1-wide
output layer of TwinCritic's forward, which it computes elementwise (a multiply and a sum: 0.3% of the
arithmetic, and several times faster there than a product with one output column). TD3's policy and
target step happens every d = policy_delay updates: its products count 1/d per update (the figures
are the mean over d updates). **Not counted:** elementwise work (ReLU, tanh, losses, the
Gaussian's log-probability, concatenation and splitting, bias gradients, which are column sums),
Adam's steps, the target networks' lerp, random numbers. FLOP = 2 × MAC.

**Independent check.** FlopCounterMode (torch.utils.flop_counter) counts the matrix FLOP that
autograd actually runs, over one real update per step kind of a fresh learner (TD3: a critic-only
update and one with the policy step, averaged); its figure is in every table beside 2 × MAC.

**The rate.** "mix" is the update's own products run once each per update as plain calls, with the
same shapes and layouts autograd uses for a Linear layer (addmm(b, x, Wᵀ) forward, dy.mm(W) and
dyᵀ.mm(x) backward; the weights one tensor per network and layer, the activations their own; the twin
critics as two calls each, where the batched critic makes one bmm of them): FLOP / its time. "largest"
is torch.mm of the update's largest product on contiguous operands. **The floor uses the mix rate**:
floor = FLOP / mix rate, i.e. the time the update's matrix products take alone, dispatch included.
The ratio is update time / floor; what is above 1 is everything else an update does (elementwise
kernels, autograd's bookkeeping, Adam, Python).

**B = 1** is the same update() on one-row batches: what does not shrink with the batch. That is
every operation's dispatch (Python, autograd, the kernel launch), and also the work that scales
with the parameter count rather than with B: Adam's step, zero_grad, the target lerp, and every
product reading its whole weight matrix once."""


def _m(x: float) -> str:
    return f"{x / 1e6:,.3f} M"


def _iqr(s: dict, key: str, fmt: str) -> str:
    lo, hi = s["quartiles"][key]
    return f"{format(s[key], fmt)} ({format(lo, fmt)}–{format(hi, fmt)})"


def machine(threads: int) -> dict:
    cpu = "unknown CPU"
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True).stdout
        except OSError:
            return ""

    changed = [line.split(maxsplit=1)[1] for line in git("status", "--porcelain", "learner", "proto").splitlines()
               if line.strip()]
    return {"cpu": cpu, "cores": os.cpu_count(), "torch": torch.__version__,
            "blas": "MKL" if torch.backends.mkl.is_available() else "no MKL",
            "capability": torch.backends.cpu.get_cpu_capability(), "threads": threads,
            "python": platform.python_version(), "commit": commit_of()[:12],
            "uncommitted": changed, "loadavg": list(os.getloadavg())}


def render(res: dict) -> str:
    mc, cases = res["machine"], res["cases"]
    dirty = f" with uncommitted changes to {', '.join(mc['uncommitted'])}" if mc["uncommitted"] else ""
    lines = [
        "# The floor of one update: its matrix products at this core's GEMM rate",
        "",
        f"Command: `{res['command']}`: {res['rounds']} rounds of {res['seconds']:g} s windows, the measurements "
        f"interleaved; medians over the rounds, interquartile ranges in brackets. {res['date']}, commit "
        f"{mc['commit']}{dirty}.",
        "",
        f"Machine: {mc['cpu']}, {mc['cores']} cores; torch {mc['torch']} ({mc['blas']}, {mc['capability']}), "
        f"Python {mc['python']}; **{mc['threads']} thread** (torch.set_num_threads; flush-to-zero on, as a learner "
        f"runs). Load average at the start {mc['loadavg'][0]:.2f}; hypervisor steal during the rounds "
        f"{res['steal_cores']:.3f} cores; the run took {res['wall_s']:.0f} s.",
        "",
        f"**Goal: update time / floor ≤ {GOAL_RATIO} for TD3 and SAC.**",
        "",
        "Times are this thread's CPU time (time.thread_time): the machine runs other work, and the wall clock "
        "also counts the turns the OS gives it. The wall-clock ratio is beside it, and every figure by both "
        "clocks is in each algorithm's table.",
        "",
        "| algorithm | network, B | MACs / update | FlopCounterMode = 2×MAC | GEMM rate, mix (GFLOP/s) | "
        "GEMM rate, largest (GFLOP/s) | floor (ms) | update (ms) | ratio | goal | ratio, wall clock | "
        "B = 1 (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, c in cases.items():
        s, w = c["summary"]["cpu"], c["summary"]["wall"]
        goal = ("met" if s["ratio"] <= GOAL_RATIO else "not met") if name in GOAL_CASES else "—"
        check = "yes" if c["flop_counter"]["flop"] == c["flop"] else f"**no**: {_m(c['flop_counter']['flop'] / 2)}"
        lines.append(f"| {name} | {'-'.join(map(str, c['hidden']))}, {c['batch_size']} | {_m(c['macs'])} | {check} | "
                     f"{s['mix_gflops']:.1f} | {s['largest_gflops']:.1f} | {s['floor_ms']:.3f} | "
                     f"{s['update_ms']:.3f} | **{s['ratio']:.2f}** | {goal} | {w['ratio']:.2f} | {s['b1_ms']:.3f} |")
    lines += ["", COUNTED]
    for name, c in cases.items():
        s, w, fc = c["summary"]["cpu"], c["summary"]["wall"], c["flop_counter"]
        per_fc = ", ".join(_m(sum(u.values())) for u in fc["per_update"])
        delay = f", d = {c['policy_delay']} (a policy step every d-th update)" if c["policy_delay"] else ""

        def row(label: str, key: str, fmt: str, unit: str, s: dict = s, w: dict = w) -> str:
            return f"| {label} | {_iqr(s, key, fmt)} {unit} | {_iqr(w, key, fmt)} {unit} |"

        lines += [
            "", f"## {TITLES[name]}", "",
            f"{c['env']} shapes: obs {c['obs_dim']}, {'actions' if name == 'dqn' else 'act'} {c['act_dim']}; "
            f"hidden {'-'.join(map(str, c['hidden']))}, B = {c['batch_size']}{delay}.",
            "",
            f"MACs per update: **{c['macs']:,.0f}** ({_m(c['macs'])}); FLOP {c['flop']:,.0f}. FlopCounterMode over "
            f"real updates: {fc['flop']:,.0f} FLOP per update (its updates: {per_fc}): "
            f"{'equal to 2 × MAC' if fc['flop'] == c['flop'] else '**not 2 × MAC**'}.",
            "",
            "| | thread CPU time | wall clock |", "|---|---|---|",
            row("GEMM rate, the update's mix (the floor's rate)", "mix_gflops", ".1f", "GFLOP/s"),
            row(f"GEMM rate, largest product {c['largest']['shape']}", "largest_gflops", ".1f", "GFLOP/s"),
            f"| floor = FLOP / mix rate | {s['floor_ms']:.3f} ms | {w['floor_ms']:.3f} ms |",
            f"| floor at the largest product's rate | {s['floor_at_largest_ms']:.3f} ms | "
            f"{w['floor_at_largest_ms']:.3f} ms |",
            row("update()", "update_ms", ".3f", "ms"),
            f"| update()'s own rate, FLOP / its time | {s['update_gflops']:.1f} GFLOP/s | "
            f"{w['update_gflops']:.1f} GFLOP/s |",
            f"| **ratio update / floor** | **{s['ratio']:.2f}** | {w['ratio']:.2f} |",
            row("update() at B = 1 (what does not shrink with B)", "b1_ms", ".3f", "ms"),
            "",
            "| part | MACs per update | share |", "|---|---|---|",
        ]
        lines += [f"| {part} | {_m(v)} | {v / c['macs']:.1%} |" for part, v in c["parts"].items()]
        lines += ["", "Where the time goes (torch.profiler over real updates; each share applied to the update's "
                  "median time; the profiler slows small ops most, so the last rows read high):", "",
                  "| work | share | ms per update |", "|---|---:|---:|"]
        lines += [f"| {k} | {v:.1%} | {v * s['update_ms']:.2f} |" for k, v in c["profile"].items()]
        lines += ["", "By kind: " + "; ".join(f"{k} {_m(v)} ({v / c['macs']:.1%})" for k, v in c["kinds"].items())
                  + "."]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict:
    args = list(sys.argv[1:] if argv is None else argv)
    cfg = tyro.cli(FloorConfig, args=args, description=__doc__)
    configure_torch(1)  # one intra-op thread and flush-to-zero, as a learner runs

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    t_start = time.monotonic()
    mach = machine(torch.get_num_threads())
    prepared = {name: measure_case(CASES[name], cfg, log) for name in cfg.cases}
    # Rounds: every case's four measurements, the order rotating from round to round, so that a
    # slow stretch of the machine (the other tenants, the background work) falls on all of them.
    st0, w0 = steal_seconds(), time.monotonic()
    for r in range(cfg.rounds):
        for name, (_, timed) in prepared.items():
            k = (r + list(prepared).index(name)) % len(MEASUREMENTS)
            for m in MEASUREMENTS[k:] + MEASUREMENTS[:k]:
                timed[m].measure()
        log(f"[round {r + 1}/{cfg.rounds}] update ms (CPU time): "
            + ", ".join(f"{n} {t['update'].cpu[-1] * 1e3:.2f}" for n, (_, t) in prepared.items()))
    steal = (steal_seconds() - st0) / max(time.monotonic() - w0, 1e-9)
    cases = {name: info | {"summary": {clock: summarise(info, timed, clock) for clock in ("cpu", "wall")}}
             for name, (info, timed) in prepared.items()}
    res = {"command": " ".join(["python -m bench.floor", *map(shlex.quote, args)]),
           "date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"), "rounds": cfg.rounds,
           "seconds": cfg.seconds, "machine": mach, "steal_cores": steal, "wall_s": time.monotonic() - t_start,
           "goal_ratio": GOAL_RATIO, "cases": cases}
    md = render(res)
    print(md, end="")
    cfg.out.parent.mkdir(parents=True, exist_ok=True)
    cfg.out.write_text(md)
    if cfg.json_out is not None:
        cfg.json_out.parent.mkdir(parents=True, exist_ok=True)
        cfg.json_out.write_text(json.dumps(res, indent=1) + "\n")
    return res


if __name__ == "__main__":
    main()
