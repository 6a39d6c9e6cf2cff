"""Over 10,000 malformed or hostile payloads on every key a live run listens to: no process dies, each
payload is one counted rejection at each process that receives it (in that process's status), nothing
of them enters the buffer, and beta and b follow eq. (2) from the learners' own reports alone."""

from __future__ import annotations

import json
import os
import signal
from collections import Counter

import msgpack
import numpy as np
import pytest
from conftest import child_pid, events, finish, learner_pid

from chief.logic import period_distances, update_beta
from proto import (
    Budget,
    Control,
    DecodeError,
    DistanceReport,
    EpisodeReward,
    EvalResult,
    Guide,
    Keys,
    LearnerStatus,
    Message,
    ReplayStatus,
    SampleRequest,
    Steps,
    TrainStats,
    Transitions,
)
from proto.codec import MAX_PAYLOAD
from proto.transport import BLOCK

pytestmark = pytest.mark.slow

N = 2
M = 50  # SMALL_RUN's --period
OBS, ACT = 4, 1  # InvertedPendulum-v5
WIDTH = 2 * OBS + ACT + 2  # D's rows (proto/rows.py)


def _valid(kind: type[Message], i: int, rng: np.random.Generator, params: dict) -> Message:
    f32 = np.float32
    if kind is Transitions:
        rows = rng.normal(size=(3, WIDTH)).astype(f32)
        rows[:, -1] = 0.0
        return Transitions(learner=i, t=5, rows=rows, truncated=np.zeros(3, bool))
    if kind is EpisodeReward:
        return EpisodeReward(learner=i, t=5, episode=1, reward=3.0, length=5)
    if kind is DistanceReport:
        return DistanceReport(learner=i, period=1, t=M, ref_period=0, distance=0.1, env_steps=50, updates=10)
    if kind is EvalResult:
        return EvalResult(learner=i, index=0, t=5, env_steps=10, mean_return=1.0, returns=[1.0, 1.0])
    if kind is LearnerStatus:
        return LearnerStatus(learner=i, t=5, env_steps=5, episodes=0, updates=0, updates_per_s=0.0, steps_per_s=0.0,
                             transitions_sent=5, guide_period=0)
    if kind is TrainStats:
        return TrainStats(learner=i, t=5, updates=3, updates_per_s=1.0, means={"loss/critic": 0.5})
    if kind is Guide:
        return Guide(period=10**6, t=10**6 * M, best=0, beta=1.0, params=params, budget_seq=1)
    if kind is Budget:
        return Budget(t_stop=10**9, seq=1)
    if kind is Steps:
        return Steps(learner=i, incarnation="fuzz", seq=1, born=0.0, t=5, env_steps=5, transitions_sent=5)
    if kind is Control:
        return Control(command="exit", reason="fuzz")
    if kind is ReplayStatus:
        return ReplayStatus(size=1, capacity=10, inserts=1, sample_requests=0, batches_served=0, insert_rate=0.0,
                            sample_rate=0.0, received={"0": 10**9}, durable={"0": 10**9}, incarnations={"0": "x"})
    raise AssertionError(kind)


def _mutate(body: dict, rng: np.random.Generator, kind: type[Message]) -> bytes:
    """One hostile variant of a valid message's msgpack map."""
    body = dict(body)
    fields = [k for k in body if k not in ("v", "kind")]
    arrays = [k for k in fields if isinstance(body[k], dict) and set(body[k]) == {"dtype", "shape", "data"}]
    floats = [k for k in fields if isinstance(body[k], float)]
    ints = [k for k in fields if isinstance(body[k], int) and not isinstance(body[k], bool)]
    choice = rng.integers(12)
    if choice == 0:
        body["v"] = [1, 2, True, 3.0, "3", None][rng.integers(6)]
    elif choice == 1:
        body["kind"] = ["", "guide2", None, 7][rng.integers(4)]
    elif choice == 2:
        required = [k for k in fields if k not in ("incarnation", "reason", "expected_transitions", "d_best",
                                                   "d_change", "rejected", "last_reward", "last_eval", "phase",
                                                   "evals", "update_s")]
        del body[required[rng.integers(len(required))]]
    elif choice == 3:
        body[fields[rng.integers(len(fields))]] = ["x", [1, 2], {"a": 1}, b"\x00"][rng.integers(4)]
    elif choice == 4 and floats:
        body[floats[rng.integers(len(floats))]] = [float("nan"), float("inf"), -float("inf"), 1e300, -1e39][
            rng.integers(5)]
    elif choice == 5 and arrays:
        name = arrays[rng.integers(len(arrays))]
        a = dict(body[name])
        a.update([{"dtype": "<c8"}, {"dtype": ">f4"}, {"dtype": "<f2"}, {"shape": [0, 2**63 - 1]},
                  {"shape": [0, 2**64 - 1]}, {"shape": [*a["shape"], 2]}, {"shape": [-1]}, {"shape": [1] * 9},
                  {"data": a["data"][:-1]}, {"data": np.full(max(1, len(a["data"]) // 4), np.nan, "<f4").tobytes()},
                  ][rng.integers(10)])
        body[name] = a
    elif choice == 6 and "learner" in body:
        body["learner"] = [99, -1, 2**40, N][rng.integers(4)]
    elif choice == 7:
        return msgpack.packb(body, use_bin_type=True)[: rng.integers(1, 40)]  # truncated
    elif choice == 8 and ints:
        body[ints[rng.integers(len(ints))]] = [True, 1.5, None][rng.integers(3)]
    elif choice == 9 and kind is Guide:
        body.update([{"best": 99}, {"t": body["t"] + 1}, {"params": {"w": body["params"][next(iter(body["params"]))]}},
                     {"best": -2}][rng.integers(4)])
    elif choice == 10:
        return msgpack.packb([None] * int(rng.integers(70_000, 100_000)))  # a flood of nils
    else:
        return rng.bytes(int(rng.integers(0, 300)))  # random bytes
    return msgpack.packb(body, use_bin_type=True)


def _accepted(kind: type[Message], payload: bytes, key_id: int | None, params: dict) -> bool:
    """Whether a receiver would take `payload` (mirrors the receivers' checks, so the expected counts are exact)."""
    try:
        msg = kind.decode(payload)
    except DecodeError:
        return False
    if kind is Guide:
        assert isinstance(msg, Guide)
        shapes_ok = set(msg.params) == set(params) and all(msg.params[k].shape == params[k].shape for k in params)
        return -1 <= msg.best < N and shapes_ok and msg.t == msg.period * M
    if kind in (Control, ReplayStatus, Budget):
        return True
    learner = msg.learner  # type: ignore[attr-defined]
    if kind is Transitions:  # the replay server's checks beyond decoding: its width, then the rows' values
        assert isinstance(msg, Transitions)
        try:
            Transitions.check_rows(msg.rows)
        except DecodeError:
            return False
        if msg.rows.shape[1] != WIDTH:
            return False
    return 0 <= learner < N and key_id == learner


def _counted(obs) -> Counter:
    """The rejections each process's newest status counts: (process, kind) -> count."""
    got: Counter[tuple[str, str]] = Counter()
    for name, status in [("chief", obs.chief[-1:]), ("replay", obs.replay[-1:]),
                         *[(f"learner{i}", obs.learners.get(i, [])[-1:]) for i in range(N)]]:
        for st in status:
            got.update({(name, k): v for k, v in st.rejected.items()})
    return got


def _send_hostile(obs, keys: Keys) -> tuple[int, Counter]:
    """Every hostile payload, then a wait until the processes other than the frozen learner 0 counted
    theirs: the payloads sent and the rejections each process must count."""
    params = {k: np.zeros_like(v) for k, v in obs.guides[max(obs.guides)].params.items()}
    rng = np.random.default_rng(0)
    s = obs.session
    expect: Counter[tuple[str, str]] = Counter()  # (process, kind) -> rejections it must count
    targets: list[tuple[type[Message], str, int | None, list[str]]] = [
        (Transitions, keys.transitions(0), 0, ["replay"]),
        (Transitions, keys.transitions(1), 1, ["replay"]),
        (Transitions, keys.transitions(7), 7, ["replay"]),
        (Transitions, keys.transitions("x"), None, ["replay"]),
        *[(k, key(i), i, ["chief"]) for k, key in ((EpisodeReward, keys.episode), (DistanceReport, keys.report),
                                                  (EvalResult, keys.evaluation), (LearnerStatus, keys.learner_status),
                                                  (TrainStats, keys.train_stats), (Steps, keys.steps))
          for i in (0, 1, 5)],
        (Budget, keys.budget, None, [f"learner{i}" for i in range(N)]),
        (Guide, keys.guide, None, [f"learner{i}" for i in range(N)]),
        (Control, keys.control, None, ["replay", *[f"learner{i}" for i in range(N)]]),
        # The chief reads the server's statuses too: its last one is D's final count (end.json).
        (ReplayStatus, keys.replay_status, None, ["chief", *[f"learner{i}" for i in range(N)]]),
    ]
    sent = 0
    # Sample requests first, while the run is surely going (a run past its budget has no server to
    # answer): garbage, and requests over the reply cap (64 x 65536 would be a 185 MB reply).
    for j in range(300):
        payload = [rng.bytes(20), SampleRequest(learner=0, batches=64, batch_size=65536).encode(),
                   SampleRequest(learner=0, batches=2048, batch_size=1).encode(),
                   SampleRequest(learner=0, batches=0, batch_size=100).encode()][j % 4]
        replies = list(s.get(keys.replay_sample, payload=payload, timeout=10))
        assert len(replies) == 1 and replies[0].err is not None, replies
        expect[("replay", "sample_request")] += 1
        sent += 1
    while sent < 10_300:
        kind, key, key_id, receivers = targets[rng.integers(len(targets))]
        valid = _valid(kind, key_id if key_id is not None and 0 <= key_id < N else 0, rng, params)
        payload = _mutate(msgpack.unpackb(valid.encode(), raw=False), rng, kind)
        if _accepted(kind, payload, key_id, params):
            continue  # a mutation that left a valid message (e.g. a field set to its own type)
        s.put(key, payload, congestion_control=BLOCK)
        for r in receivers:
            expect[(r, kind.KIND)] += 1
        sent += 1
    # Oversized payloads, on the buffer's and the chief's keys.
    for kind, key, r in ((Transitions, keys.transitions(0), "replay"), (DistanceReport, keys.report(0), "chief")):
        s.put(key, b"\x00" * (MAX_PAYLOAD + 1), congestion_control=BLOCK)
        expect[(r, kind.KIND)] += 1
        sent += 1
    assert sent >= 10_000
    print(f"sent {sent} hostile payloads; rejections expected: {dict(expect)}")
    others = Counter({k: v for k, v in expect.items() if k[0] != "learner0"})
    obs.wait(lambda: +Counter({k: v for k, v in _counted(obs).items() if k[0] != "learner0"}) == others, 120,
             f"the rejections of the {sent} sent counted, learner 0's aside")
    return sent, expect


def test_ten_thousand_hostile_payloads(tmp_path, endpoint, observed_run):
    run = "fuzz"
    # Learners act in an env process: freezing learner 0's holds the run (learner 1 waits at the barrier
    # or at its t_stop) while the payloads go out, however fast or slow the machine, and every process
    # is there to count what it rejected. Learner 0's Zenoh session counts on; its status waits for SIGCONT.
    p, obs = observed_run(run, N, 12000, "--restarts", "0", "--seed", "5", "--env-process", "on")
    keys = Keys(run)
    obs.wait(lambda: max(obs.guides, default=-1) >= 1 and len(obs.learners) == N and len(obs.replay) > 0, 120,
             "guide 1 and every learner's status")
    held = child_pid(learner_pid(run, endpoint, 0), "ipe-env")
    os.kill(held, signal.SIGSTOP)
    try:
        sent, expect = _send_hostile(obs, keys)
    finally:
        os.kill(held, signal.SIGCONT)
    obs.wait(lambda: _counted(obs) == expect, 120, f"the rejections counted to match the {sent} sent")
    code, out = finish(p, timeout=400)
    assert code == 0, out[-3000:]
    assert _counted(obs) == expect
    # Nothing hostile entered D: its inserts are the learners' own transitions.
    inserts = events(tmp_path / run, "replay", "final")[-1]["inserts"]
    assert inserts == sum(obs.learners[i][-1].transitions_sent for i in range(N)) >= 12000
    # beta and b: every period step follows eq. (2) and (3) from the recorded reports of learners 0..N-1.
    rows = [json.loads(line) for line in (tmp_path / run / "periods.jsonl").read_text().splitlines()]
    assert len(rows) >= 3
    for prev, row in zip(rows, rows[1:], strict=False):
        reports = {int(k): v for k, v in row["reports"].items()}
        assert set(reports) <= set(range(N))
        d_best, d_change = period_distances(reports, prev["best"])
        assert (d_best, d_change) == (row["d_best"], row["d_change"])
        assert row["beta"] == update_beta(prev["beta"], d_best, d_change, 0.04, 2.0)
        assert 0 <= row["best"] < N
