"""A recorded run: with the same seed a run starts from the same parameters and takes the same
random-phase transitions (t < T_initial) as the recording, whatever the code's structure.

After T_initial a run is not bit-reproducible (which mini-batches a learner gets depends on arrival
times), so only the start and the random phase are compared. The digests were recorded with the
pinned versions of constraints.txt; a deliberate change of the start or of the random phase records
them again (run this test with IPE_RECORD=1 and copy the printed values).
"""

from __future__ import annotations

import hashlib
import os
from typing import NamedTuple

import numpy as np
import pytest
from conftest import finish

from proto import Transitions, params_digest
from proto.envspec import dims_of

pytestmark = pytest.mark.slow  # a real run or more: left out of the quick loop (pytest -m "not slow")

T_INITIAL = 60


class Step(NamedTuple):
    """One recorded transition, its fields as the digest reads them."""

    t: int
    obs: np.ndarray
    action: np.ndarray
    reward: float
    next_obs: np.ndarray
    terminated: bool
    truncated: bool
RECORDED = {"guide0": "ea9b64aabf53d360", "transitions": {0: "dcda0c43070a20f0", 1: "b2d000cbbf938109"}}


def _digest(rows: list[Step]) -> str:
    h = hashlib.sha256()
    for m in sorted(rows, key=lambda m: m.t):
        h.update(f"{m.t};{m.reward!r};{m.terminated};{m.truncated};".encode())
        for a in (m.obs, m.action, m.next_obs):
            h.update(np.ascontiguousarray(a, dtype=np.float32).tobytes())
    return h.hexdigest()[:16]


def test_the_start_and_the_random_phase_match_the_recording(observed_run):
    run = "it-recorded"
    n = 2
    got: dict[int, list[Step]] = {i: [] for i in range(n)}

    p, obs = observed_run(run, n, 400, "--t-initial", str(T_INITIAL), "--seed", "3")

    o = dims_of("InvertedPendulum-v5").obs_dim

    def on_transition(sample) -> None:
        g = obs.rejects.decode(Transitions, sample.payload.to_bytes())
        if g is None:
            return
        # A learner sends its steps in groups, as D stores them: each row back into the transition it was.
        ms = [Step(t=g.t + j, obs=r[:o], action=r[o:-o - 2], reward=float(r[-o - 2]), next_obs=r[-o - 1:-1],
                   terminated=bool(r[-1]), truncated=bool(g.truncated[j])) for j, r in enumerate(g.rows)]
        with obs.lock:
            got[g.learner].extend(m for m in ms if m.t < T_INITIAL)
            obs.changed.notify_all()

    obs.decls.append(obs.session.declare_subscriber(obs.keys.transitions("*"), on_transition))
    obs.wait(lambda: all(len(got[i]) == T_INITIAL - 1 for i in range(n)) and 0 in obs.guides, 300,
             "the random phase of both learners and guide 0")
    code, out = finish(p, timeout=300)
    assert code == 0, out[-3000:]
    found = {"guide0": params_digest(obs.guides[0].params), "transitions": {i: _digest(got[i]) for i in range(n)}}
    if os.environ.get("IPE_RECORD"):
        print(f"\nRECORDED = {found!r}")
    assert [m.t for m in sorted(got[0], key=lambda m: m.t)] == list(range(1, T_INITIAL))
    assert found == RECORDED
