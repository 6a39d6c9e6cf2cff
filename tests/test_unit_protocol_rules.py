"""The rules a program taking part in a run must know beyond the message formats (proto/README.md,
"Rules a client must know"), asserted on the chief's own classes with a stand-in for the Zenoh
session: guide 0 and the policy query, the distance reports and eq. (3), the barrier, the best
learner (section 3), the budget and t_stop. No process, no network, no torch."""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from types import SimpleNamespace

import msgspec
import numpy as np
import pytest

from chief.core import ChiefCore
from chief.inbox import Inbox
from chief.learners import Learners
from chief.logic import update_beta
from chief.methods.ipe import IPE
from chief.periods import Periods
from chief.policies import PolicyFetcher
from chief.server import Chief
from proto import (
    Budget,
    Control,
    DistanceReport,
    EpisodeReward,
    Guide,
    Keys,
    PolicyReply,
    RejectCounter,
    ReplayStatus,
    RunConfig,
    Steps,
)
from proto.transport import AliveSet

RUN = "rules"
KEYS = Keys(RUN)
M = 50
LOG = logging.getLogger("test")


# --- a stand-in for the Zenoh session ------------------------------------------------------------

class _Liveliness:
    def declare_subscriber(self, key, callback, history=False):
        return SimpleNamespace(undeclare=lambda: None)

    def get(self, key, timeout=2.0):
        return []  # Chief.finished asks the network again: nothing more is there


class FakeSession:
    """Answers policy queries from `policies` ({learner: [payload bytes]}); `on_get(i)` runs first."""

    def __init__(self):
        self.policies: dict[int, list[bytes]] = {}
        self.asked: list[int] = []
        self.on_get = lambda i: None

    def liveliness(self):
        return _Liveliness()

    def get(self, key, timeout=2.0):
        i = Keys.last_chunk_int(key, 2)
        self.asked.append(i)
        self.on_get(i)
        return [SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda b=b: b), key_expr=key))
                for b in self.policies.get(i, [])]


def params(scale: float = 0.0, dtype=np.float32) -> dict[str, np.ndarray]:
    return {"net.0.weight": np.full((4, 3), scale, dtype), "net.0.bias": np.full((4,), scale, dtype)}


def cfg_of(n: int = 3, **kw) -> RunConfig:
    return RunConfig(run=RUN, learners=n, period=M, t_initial=M, env_steps=3000, **kw)


def learners_of(session: FakeSession, n: int, alive=None, recent_episodes: int = 10) -> Learners:
    ls = Learners(n, recent_episodes, AliveSet(session, KEYS.alive_all("learner")))
    for i in range(n) if alive is None else alive:
        ls.alive._set(i, True)
    return ls


_SEQ = itertools.count(1)


def status(i: int, phase: str, t: int = 0, env_steps: int = 0) -> Steps:
    """Learner i's step account as its sender would send it next (seq rising: each is newer)."""
    return Steps(learner=i, incarnation=f"inc{i}", seq=next(_SEQ), born=0.0, t=t, env_steps=env_steps,
                 transitions_sent=env_steps, done=phase == "done")


def report(i: int, k: int, distance: float, ref_period: int | None = None, env_steps: int | None = None):
    return DistanceReport(learner=i, period=k, t=k * M, ref_period=k - 1 if ref_period is None else ref_period,
                          distance=distance, env_steps=k * M if env_steps is None else env_steps, updates=0,
                          incarnation=f"inc{i}")


def episode(i: int, reward: float, t: int = M) -> EpisodeReward:
    return EpisodeReward(learner=i, t=t, episode=1, reward=reward, length=10)


def fetcher(session: FakeSession, learners: Learners, layout, rejects: RejectCounter | None = None) -> PolicyFetcher:
    """The chief's policy query; `layout()` is the guide whose phi^b replies must fit (None before guide 0)."""
    return PolicyFetcher(session, KEYS, rejects or RejectCounter(LOG), learners.live, lambda s: None, layout,
                         threading.Event())


class Harness:
    """The chief's period step (chief/periods.py) on real Learners, with guide 0 already out.

    `fetch_policy` answers for every learner in `answering` with its period-k snapshot, and records
    whom it was asked for."""

    def __init__(self, n: int = 3, alive=None, prev_best: int = -1, **cfg_kw):
        self.cfg = cfg_of(n, **cfg_kw)
        self.learners = learners_of(FakeSession(), n, alive, self.cfg.recent_episodes)
        self.rows: list[dict] = []
        self.guides: list[Guide] = []
        self.budgets: list[Budget] = []
        self.asked: list[int] = []
        self.answering = set(range(n))
        self.periods = Periods(self.cfg, self.learners, IPE(), SimpleNamespace(period_row=self.rows.append),
                               self._fetch, self.guides.append, self.budgets.append)
        self.periods.publish(Guide(period=0, t=0, best=-1, beta=1.0, params=params(),
                                   budget_seq=self.periods.set_t_stop(1000).seq))
        self.periods.best = prev_best

    def _fetch(self, i: int, period: int | None) -> PolicyReply | None:
        self.asked.append(i)
        if i not in self.answering:
            return None
        return PolicyReply(learner=i, t=(period or 0) * M, period=period or 0, params=params(float(i + 1)))

    def reports(self, k: int, distances: dict[int, float]) -> None:
        for i, d in distances.items():
            assert self.periods.add(i, report(i, k, d))


# --- 1 and 2: d_best and d_change (eq. 3) ----------------------------------------------------------

def test_first_guide_after_guide_0_has_no_d_change_and_beta_counts_it_as_0():
    # Guide 0 names no best learner (b = -1): nobody moved "unguided", so the first period step has no
    # D_change; D_best is the mean over every report, and eq. (2) runs with D_change = 0.
    h = Harness()
    h.reports(1, {0: 0.01, 1: 0.02, 2: 0.03})
    h.periods.end(1)
    g = h.guides[-1]
    assert (g.period, g.t) == (1, M)
    assert g.d_change is None
    assert g.d_best == pytest.approx(0.02)
    assert g.beta == update_beta(1.0, g.d_best, 0.0, h.cfg.d_search, h.cfg.rho)


def test_d_best_and_d_change_are_measured_against_the_previous_guides_best():
    # Learner 1 was b in guide 1, so the period-2 reports measured the distance to its phi (eq. 3):
    # D_change is learner 1's own report and D_best the mean of the others, even though guide 2
    # names learner 0 as its new b.
    h = Harness(prev_best=1)
    for i, r in ((0, 500.0), (1, 100.0), (2, 10.0)):
        h.learners.episode(i, episode(i, r))
    h.reports(2, {0: 0.3, 1: 0.07, 2: 0.1})
    h.periods.end(2)
    g = h.guides[-1]
    assert g.best == 0
    assert g.d_change == 0.07
    assert g.d_best == pytest.approx((0.3 + 0.1) / 2)


def test_no_d_best_leaves_beta_as_it_was():
    # Only b reported: no learner i != b, no D_best, so eq. (2) is not applied this period.
    h = Harness(prev_best=1)
    h.periods.beta = 4.0
    h.reports(2, {1: 0.5})
    h.periods.end(2)
    g = h.guides[-1]
    assert (g.d_best, g.d_change, g.beta) == (None, 0.5, 4.0)


# --- 3: guide 0 and the policy query -------------------------------------------------------------

def test_guide_0_takes_phi_from_the_lowest_live_learner_that_answers_with_float32_params():
    # Algorithm 1, line 1: every learner starts from the same phi, so any one's t = 0 policy is phi^init.
    # The chief asks the live learners in id order; learner 1 dies while asked, learner 2 answers with
    # float64 arrays (refused: no learner would accept a guide built from them), so learner 3's reply
    # is taken. Its names, shapes, t and period are taken as they are, and its layout becomes the run's.
    session = FakeSession()
    cfg = cfg_of(4, start_timeout=0.0)
    learners = learners_of(session, 4, alive=[1, 2, 3])
    session.policies[2] = [PolicyReply(learner=2, t=0, period=0, params={"w": np.ones((2, 2), np.float64)}).encode()]
    session.policies[3] = [PolicyReply(learner=3, t=350, period=7, params={"w": np.ones((2, 2), np.float32)}).encode()]
    session.on_get = lambda i: learners.alive._set(1, False) if i == 1 else None
    guides: list[Guide] = []
    budgets: list[Budget] = []
    ns = SimpleNamespace(cfg=cfg, learners=learners, started_at=time.monotonic(), phase="start", t0_run=None)
    ns.periods = Periods(cfg, learners, IPE(), SimpleNamespace(period_row=lambda row: None), None, guides.append,
                         budgets.append)
    ns.fetch_policy = fetcher(session, learners, lambda: ns.periods.guide)
    assert ChiefCore.start(ns)
    assert session.asked[:3] == [1, 2, 3]
    (g,) = guides
    assert (g.period, g.t, g.best, g.beta) == (0, 0, -1, cfg.beta_init)
    assert (g.d_best, g.d_change) == (None, None)
    assert set(g.params) == {"w"} and g.params["w"].dtype == np.float32
    # t_stop shares the budget among the learners live at the start (3 of 4 here), rounded up; it went
    # out before the guide that names it.
    (b,) = budgets
    assert b.t_stop == math.ceil(cfg.env_steps / 3) and g.budget_seq == b.seq == 1


def test_policy_reply_after_guide_0_must_fit_guide_0s_layout():
    session = FakeSession()
    learners = learners_of(session, 3)
    g0 = Guide(period=0, t=0, best=-1, beta=1.0, params=params(), budget_seq=1)
    rejects = RejectCounter(LOG)
    fetch = fetcher(session, learners, lambda: g0, rejects)
    bad = {
        0: {"net.0.weight": np.zeros((4, 3), np.float32)},  # a name missing
        1: {"net.0.weight": np.zeros((4, 4), np.float32), "net.0.bias": np.zeros(4, np.float32)},  # a shape
        2: params(dtype=np.float64),  # the dtype (float32 only)
    }
    for i, p in bad.items():
        session.policies[i] = [PolicyReply(learner=i, t=M, period=1, params=p).encode()]
        assert fetch(i, 1, timeout=5.0) is None  # refused at once, not asked again
    assert rejects.counts == {"policy": 3}
    session.policies[0] = [PolicyReply(learner=0, t=M, period=1, params=params(1.0)).encode()]
    assert fetch(0, 1, timeout=5.0).params["net.0.weight"][0, 0] == 1.0


def test_policy_reply_must_name_the_asked_learner_and_with_the_barrier_be_of_period_k_or_later():
    session = FakeSession()
    learners = learners_of(session, 3)
    g0 = Guide(period=0, t=0, best=-1, beta=1.0, params=params(), budget_seq=1)
    fetch = fetcher(session, learners, lambda: g0)
    session.policies[1] = [PolicyReply(learner=2, t=3 * M, period=3, params=params()).encode()]
    assert fetch(1, 3, timeout=0.3) is None  # another learner's policy on learner 1's key
    session.policies[1] = [PolicyReply(learner=1, t=2 * M, period=2, params=params()).encode()]
    assert fetch(1, 3, timeout=0.3) is None  # an older snapshot: asked again until the timeout
    assert fetch(1, None, timeout=0.3).period == 2  # --no-barrier (period None): any snapshot
    session.policies[1] = [PolicyReply(learner=1, t=0, period=4, params=params()).encode()]
    assert fetch(1, 3, timeout=0.3).period == 4  # a later period is accepted; `t` is never checked


# --- 4: the budget: t_stop and the end of the run ------------------------------------------------

def test_t_stop_at_a_period_end_shares_what_is_left_among_the_running_learners():
    # Learner 2 died after 40 steps; learner 1 is done (counted in full, not sharing). At k = 2
    # (t = 100) learners 0 and 3 report 100 steps each: 3000 - (100 + 150 + 40 + 100) = 2610 left,
    # 1305 each, so t_stop = 100 + 1305.
    h = Harness(n=4, alive=[0, 1, 3])
    h.learners.steps(1, status(1, "done", t=150, env_steps=150))
    h.learners.steps(2, status(2, "run", t=40, env_steps=40))
    h.reports(2, {0: 0.1, 3: 0.1})
    h.periods.end(2)
    assert h.budgets[-1].t_stop == 2 * M + math.ceil((3000 - 390) / 2)
    assert h.guides[-1].budget_seq == h.budgets[-1].seq  # the guide names the budget sent before it


def test_t_stop_is_kept_when_no_learner_is_running():
    h = Harness(n=2)
    for i in range(2):
        h.learners.steps(i, status(i, "done", t=M, env_steps=M))
    assert h.periods.add(0, report(0, 1, 0.1))
    h.periods.end(1)
    assert h.budgets[-1].t_stop == 1000 and len(h.budgets) == 1  # guide 0's, not sent again


def chief_ns(learners: Learners, cfg: RunConfig, controls: list[Control], held: int | None = None,
             ends: list[dict] | None = None) -> SimpleNamespace:
    """The Zenoh chief around a core of real Learners and Periods; the rest stands in. `held`: the
    replay server's final count of D (None: as many as promised); `ends`: end.json's records."""
    core = SimpleNamespace(
        records=SimpleNamespace(end=(ends if ends is not None else []).append, policies=lambda folder: None),
        cfg=cfg, phase="run", learners=learners, final_best=None, current_best=lambda: 0, run_seconds=lambda: 1.0,
        curve=SimpleNamespace(owed=lambda: 0, best_eval=lambda: None, write=lambda final=False: None),
        exports=SimpleNamespace(final=lambda steps_at: None, folder=None),
        periods=Periods(cfg, learners, IPE(), SimpleNamespace(period_row=lambda row: None), None, lambda g: None,
                        lambda b: None))
    core.conclude = lambda gone=False: ChiefCore.conclude(core, gone)
    core.finished = lambda: ChiefCore.finished(core)
    final = ReplayStatus(size=0, capacity=1, inserts=learners.transitions_promised() if held is None else held,
                         sample_requests=0, batches_served=0, insert_rate=0.0, sample_rate=0.0, phase="done")
    return SimpleNamespace(
        cfg=cfg, core=core, stop=threading.Event(), drain=lambda s: None, out=lambda line: None, replay_final=final,
        events=SimpleNamespace(emit=lambda event, **fields: None),
        status=lambda: SimpleNamespace(encode=lambda: b""), pub_status=SimpleNamespace(put=lambda b: None),
        pub_control=SimpleNamespace(put=lambda b: controls.append(Control.decode(b))))


def test_the_run_ends_when_no_live_learner_runs_and_one_said_done():
    # The chief never compares t with t_stop: a learner that reached it says so with phase "done".
    cfg = cfg_of(2)
    learners = learners_of(FakeSession(), 2)
    for i in range(2):
        learners.view[i].ever_alive = True
    ns = chief_ns(learners, cfg, [])
    assert not ns.core.finished()  # live learners without a status count as running
    learners.steps(0, status(0, "done", t=1500, env_steps=1500))
    learners.steps(1, status(1, "wait", t=1450, env_steps=1450))
    assert not ns.core.finished()  # "wait" is running too
    learners.alive._set(1, False)
    # Learner 1 gone with 50 steps of its share left: learner 0 waits at its t_stop for them, so the
    # run is not over (Periods.top_up gives it the 50), until the budget is spent.
    assert not ns.core.finished()
    # Short, and no learner live: not an end yet. A restart of the router or a lapse of the chief's link
    # reports every learner gone at once; the runner waits --peer-timeout for them to come back.
    learners.alive._set(0, False)
    assert not ns.core.finished()
    learners.alive._set(0, True)
    learners.steps(0, status(0, "done", t=1550, env_steps=1550))
    assert ns.core.finished()  # learner 0 done again, the budget spent


def test_learners_waiting_at_their_t_stop_take_a_dead_learners_share():
    # Every method: learner 0 reached its t_stop and waits for the chief's word when learner 1 dies
    # short of its own. A budget goes out with the t_stop at which learner 0 spends the rest.
    cfg = cfg_of(2)  # 3000 env steps
    learners = learners_of(FakeSession(), 2)
    loud: list[Budget] = []
    periods = Periods(cfg, learners, IPE(), SimpleNamespace(period_row=lambda row: None), None, lambda g: None,
                      loud.append)
    g5 = Guide(period=5, t=5 * M, best=1, beta=2.0, params=params(), budget_seq=periods.set_t_stop(1500).seq)
    periods.publish(g5)
    learners.steps(0, status(0, "done", t=1500, env_steps=1500))
    learners.steps(1, status(1, "run", t=1450, env_steps=1450))
    periods.top_up()
    assert [b.t_stop for b in loud] == [1500]  # learner 1 still runs: nothing to top up
    learners.alive._set(1, False)
    periods.top_up()
    assert loud[-1] == Budget(t_stop=1550, seq=2)  # 50 steps more
    periods.top_up()
    assert len(loud) == 2  # not sent again while learner 0 has not taken it
    learners.steps(0, status(0, "done", t=1550, env_steps=1550))
    periods.top_up()
    assert len(loud) == 2  # the budget is spent


def test_a_resumed_run_does_not_end_while_its_other_learners_are_coming_back():
    # Resumed from a checkpoint where learner 0 had finished and learner 1 had not: learner 0 is back
    # (done) before learner 1. That is not the end of the run, until --start-timeout gives learner 1 up.
    cfg = cfg_of(2, start_timeout=120.0)
    learners = learners_of(FakeSession(), 2, alive=[0])
    for i in range(2):
        learners.view[i].ever_alive = True
    learners.steps(0, status(0, "done", t=1500, env_steps=1500))
    ns = chief_ns(learners, cfg, [])
    ns.core.periods.expect_back({1})
    assert not ns.core.finished()
    ns.core.periods._restored_at -= 121.0
    assert not ns.core.finished()  # learner 1 given up: learner 0, waiting at its t_stop, takes its share
    learners.steps(0, status(0, "done", t=3000, env_steps=3000))
    assert ns.core.finished()


@pytest.mark.parametrize("steps,reason,code", [((1500, 1500), "budget reached", 0),
                                               ((1500, 1499), "no learner left", 1)])
def test_budget_reached_means_the_counted_env_steps_reach_the_budget(steps, reason, code):
    # Environment steps are summed over learners (section 4.1: environment steps = N t when all run),
    # from what their statuses and reports said; the exit code follows the reason.
    cfg = cfg_of(2)
    learners = learners_of(FakeSession(), 2)
    for i, n in enumerate(steps):
        learners.steps(i, status(i, "done", t=n, env_steps=n))
    controls: list[Control] = []
    assert Chief.finish(chief_ns(learners, cfg, controls)) == code
    assert [(c.command, c.reason, c.expected_transitions) for c in controls] == [("exit", reason, sum(steps))]


def test_a_run_whose_d_holds_fewer_than_promised_ends_with_5_and_records_the_shortfall():
    cfg = cfg_of(2)
    learners = learners_of(FakeSession(), 2)
    for i in range(2):
        learners.steps(i, status(i, "done", t=1500, env_steps=1500))
    controls: list[Control] = []
    ends: list[dict] = []
    assert Chief.finish(chief_ns(learners, cfg, controls, held=2990, ends=ends)) == 5
    assert controls[0].expected_transitions == 3000
    assert {k: ends[0][k] for k in ("exit", "transitions_promised", "transitions_held", "transitions_lost")} == {
        "exit": 5, "transitions_promised": 3000, "transitions_held": 2990, "transitions_lost": 10}
    ends.clear()
    assert Chief.finish(chief_ns(learners, cfg, [], ends=ends)) == 0 and ends[0]["transitions_lost"] == 0


def test_every_learner_gone_for_the_peer_timeout_ends_with_1_and_says_why():
    # Even when the counted steps reached the budget: learners that vanish without a "done" are a
    # failure of the run, and the exit message says which end it was.
    cfg = cfg_of(2)
    learners = learners_of(FakeSession(), 2)
    for i in range(2):
        learners.steps(i, status(i, "run", t=1500, env_steps=1500))
    controls: list[Control] = []
    assert Chief.finish(chief_ns(learners, cfg, controls), gone=True) == 1
    assert [c.reason for c in controls] == ["every learner gone for --peer-timeout"]


# --- 5: reports ----------------------------------------------------------------------------------

def test_ref_period_is_not_checked_and_a_report_of_an_ended_period_is_dropped():
    # A report measured against an older guide (ref_period 0 while guide 1 was out: a learner that
    # missed guide 1) counts in eq. (3) exactly as one measured against guide 1's b.
    h = Harness(prev_best=1)
    assert h.periods.add(0, report(0, 2, 0.2, ref_period=0))
    assert h.periods.add(2, report(2, 2, 0.4, ref_period=1))
    h.periods.end(2)
    assert h.guides[-1].d_best == pytest.approx(0.3)
    # Period 2 has ended: its reports (a barrier nudge sent again) are dropped, and so are earlier ones.
    assert not h.periods.add(1, report(1, 2, 9.0))
    assert not h.periods.add(1, report(1, 1, 9.0))
    assert 2 not in h.periods.reports and 1 not in h.periods.reports


def test_a_dropped_report_does_not_count_env_steps():
    h = Harness()
    core = SimpleNamespace(learners=h.learners, periods=h.periods)
    inbox = Inbox(h.cfg.learners, {DistanceReport: lambda i, msg: ChiefCore.report(core, i, msg)}, lambda i, up: None)

    def deliver(msg: DistanceReport) -> None:
        inbox._ingest((DistanceReport, SimpleNamespace(key_expr=KEYS.report(msg.learner),
                                                       payload=SimpleNamespace(to_bytes=msg.encode))))

    deliver(report(0, 1, 0.1, env_steps=50))
    assert h.learners.view[0].env_steps == 50
    h.periods.end(1)
    deliver(report(0, 1, 0.1, env_steps=70))  # period 1 is over: not kept, its steps not counted
    assert h.learners.view[0].env_steps == 50
    deliver(report(0, 2, 0.1, env_steps=100))
    assert h.learners.view[0].env_steps == 100


# --- 6: whom the chief waits for at a period end -------------------------------------------------

def test_the_chief_waits_for_every_live_learner_that_is_not_done():
    # Learner 3 is gone (no token), learner 2 is done: neither is waited for. Learner 0 ("wait") and
    # learner 1 (no status yet) are.
    h = Harness(n=4, alive=[0, 1, 2])
    h.learners.steps(0, status(0, "wait"))
    h.learners.steps(2, status(2, "done"))
    assert not h.periods.ready(1)  # no report yet
    h.reports(1, {0: 0.1})
    assert not h.periods.ready(1)
    h.reports(1, {1: 0.1})
    assert h.periods.ready(1)


def test_the_chief_goes_on_barrier_timeout_after_the_first_report():
    h = Harness(n=2, barrier_timeout=60.0)
    h.reports(1, {0: 0.1})
    assert not h.periods.ready(1)
    h.periods.first_seen[1] -= 61.0  # the first report arrived more than --barrier-timeout ago
    assert h.periods.ready(1)


def test_a_resumed_chief_waits_for_the_learners_that_were_running_at_its_checkpoint():
    # A resumed run: learner 0 is back and reports the first period after the checkpoint; learner 1,
    # running at the checkpoint, is still starting (no token yet). Period 16 waits for it as for a
    # running learner, and ends once its report is in too.
    h = Harness(n=2, alive=[0])
    h.periods.period = 15
    h.periods.expect_back({0, 1})
    h.reports(16, {0: 0.1})
    assert not h.periods.ready(16)
    h.learners.alive._set(1, True)  # back
    assert not h.periods.ready(16) and h.periods.expected_back == set()
    h.reports(16, {1: 0.2})
    assert h.periods.ready(16)


def test_a_learner_that_does_not_come_back_is_given_up_after_a_barrier_timeout():
    h = Harness(n=3, alive=[0, 1], barrier_timeout=60.0)
    h.periods.period = 15
    h.periods.expect_back({0, 1, 2})
    h.reports(16, {0: 0.1, 1: 0.1})
    assert not h.periods.ready(16)
    h.periods.first_seen[16] -= 61.0
    assert h.periods.ready(16)
    assert h.periods.expected_back == set()  # from here on it is a late joiner, if it comes at all
    h.periods.end(16)
    h.reports(17, {0: 0.1, 1: 0.1})
    assert h.periods.ready(17)


def test_a_period_without_any_report_closes_once_a_later_period_is_reported():
    h = Harness(n=2)
    assert not h.periods.ready(1)
    h.reports(2, {0: 0.1})
    assert h.periods.ready(1)


# --- 7 and 8: the best learner (section 3: highest mean of the last E_r episodic rewards) ---------

def test_best_is_chosen_among_the_live_learners_that_reported():
    # Learner 2 has the best rewards but did not report period 1 (or is gone): it cannot be b.
    h = Harness(n=3)
    for i, r in ((0, 1.0), (1, 2.0), (2, 9.0)):
        h.learners.episode(i, episode(i, r))
    h.reports(1, {0: 0.1, 1: 0.1})
    h.periods.end(1)
    assert h.guides[-1].best == 1
    # A learner that is done but still live (its token up) may still be b.
    h.learners.steps(2, status(2, "done"))
    h.reports(2, {0: 0.1, 2: 0.1})
    h.periods.end(2)
    assert h.guides[-1].best == 2


def test_without_episodes_the_previous_best_stays_else_the_lowest_id():
    h = Harness(n=3, prev_best=2)
    h.reports(1, {0: 0.1, 1: 0.1, 2: 0.1})
    h.periods.end(1)
    assert h.guides[-1].best == 2  # no learner has an episode: b is kept
    h.learners.alive._set(2, False)
    h.reports(2, {0: 0.1, 1: 0.1})
    h.periods.end(2)
    assert h.guides[-1].best == 0  # the previous b is no candidate: the lowest id


def test_a_best_learner_that_does_not_answer_is_replaced_by_the_next_best():
    h = Harness(n=3)
    for i, r in ((0, 1.0), (1, 3.0), (2, 2.0)):
        h.learners.episode(i, episode(i, r))
    h.answering = {0}
    h.reports(1, {0: 0.1, 1: 0.1, 2: 0.1})
    h.periods.end(1)
    assert h.asked == [1, 2, 0] and h.guides[-1].best == 0
    assert h.guides[-1].params["net.0.weight"][0, 0] == 1.0  # learner 0's phi
    # Nobody answers: the previous b and its phi^b stay.
    h.answering = set()
    h.reports(2, {0: 0.1, 1: 0.1, 2: 0.1})
    h.periods.end(2)
    assert h.guides[-1].best == 0 and h.guides[-1].params is h.guides[-2].params


def test_episodes_count_when_they_arrive_whatever_their_t():
    # The chief keeps each learner's last E_r returns as they arrive and selects b when it takes the
    # period step: an episode ingested before that counts for period k even if it ended after kM (a
    # learner past its barrier's timeout, --no-barrier); one ingested after it counts from k+1 on.
    h = Harness(n=2)
    h.learners.episode(0, episode(0, 5.0, t=M))
    h.reports(1, {0: 0.1, 1: 0.1})
    h.learners.episode(1, episode(1, 6.0, t=M + 20))  # after both reports, t > M
    h.periods.end(1)
    assert h.guides[-1].best == 1
    h.learners.episode(0, episode(0, 100.0, t=M + 30))
    assert h.guides[-1].best == 1  # published already
    h.reports(2, {0: 0.1, 1: 0.1})
    h.periods.end(2)
    assert h.guides[-1].best == 0  # mean(5, 100) > 6



# --- eso and drl: a dead learner's share of the budget -----------------------------------------------

def test_spread_time_step_shares_what_is_left_among_learners_at_different_t():
    from chief.logic import spread_time_step

    # 500 steps left, learners at 100 and 120: both stop at 360, (360 - 100) + (360 - 120) = 500.
    assert spread_time_step({0: 100, 1: 120}, 1000, 1500) == 360
    assert spread_time_step({0: 100, 1: 121}, 1000, 1500) == 361  # rounded up: never short of the budget
    # Spent already: every one stops where it is (a t_stop of 700 would give learner 1 50 steps more).
    assert spread_time_step({0: 700, 1: 650}, 1600, 1500) == 650
    # A learner past the level the others reach takes no step: learner 0 alone spends the 500 left
    # (learner 1 waits at its t_stop of 2000; a t_stop of (500 + 3000) / 2 = 1750 would spend 750).
    assert spread_time_step({0: 1000, 1: 2000}, 3000, 3500) == 1500
    assert spread_time_step({0: 1000, 1: 1400, 2: 3000}, 0, 1000) == 1700  # 700 + 300
    assert spread_time_step({}, 0, 1500) == 0


def test_without_periods_a_dead_learners_share_goes_to_the_others():
    # eso, drl: no period step moves t_stop, so the chief sends a budget with a new t_stop when the
    # running learners change (and the guide not again).
    from chief.methods.eso import ESO

    cfg = cfg_of(2)  # 3000 env steps: t_stop 1500 each
    learners = learners_of(FakeSession(), 2)
    quiet: list[Guide] = []
    loud: list[Budget] = []
    periods = Periods(cfg, learners, ESO(), SimpleNamespace(period_row=lambda row: None), None, quiet.append,
                      loud.append)
    periods.publish(Guide(period=0, t=0, best=-1, beta=1.0, params=params(), budget_seq=periods.set_t_stop(1500).seq))
    loud.clear()
    for i in range(2):
        learners.steps(i, status(i, "run", t=400, env_steps=400))
    periods.respread()
    assert len(quiet) == 1 and loud == []  # both running, as at the start: nothing to change
    learners.alive._set(1, False)  # learner 1 dies at t = 400
    periods.respread()
    (b,) = loud
    assert (b.seq, b.t_stop) == (2, 400 + (3000 - 800))  # learner 0 alone spends the 2200 left
    assert len(quiet) == 1  # and no guide goes again
    periods.respread()
    assert len(loud) == 1  # the same learners: not sent again
    learners.alive._set(1, True)  # it is back (restarted from a checkpoint at t = 400)
    periods.respread()
    assert loud[-1].t_stop == 1500  # shared by two again


def test_a_learner_resumed_behind_its_predecessor_gets_t_stop_from_where_it_went_on():
    # single (also eso, drl): the grid's TD3 x4 seed 3, as its chief heard it. A took t = 0..50211 and
    # was killed; B went on from A's checkpoint at 50000 and was heard of up to t = 71867 before it was
    # killed; C goes on from B's checkpoint at 70000. Each time step counts once however many took it:
    # A and B took 71868 distinct ones, and C's steps from 70000 are new only past 71867, so t_stop stays
    # 100000 throughout (counting them twice, as the grid's commit did, moved it to 97920 and left the
    # run 2080 distinct steps short).
    from chief.methods.single import Single

    cfg = RunConfig(run=RUN, learners=1, method="single", env_steps=100_000)
    learners = learners_of(FakeSession(), 1)
    loud: list[Budget] = []
    periods = Periods(cfg, learners, Single(), SimpleNamespace(period_row=lambda row: None), None, lambda g: None,
                      loud.append)
    periods.publish(Guide(period=0, t=0, best=-1, beta=1.0, params=params(),
                          budget_seq=periods.set_t_stop(100_000).seq))
    loud.clear()
    v = learners.view[0]
    v.count("A", 50212, 50212)
    v.count("B", 0, 50000)
    v.resumed("B", 50000, "A", 0)
    v.count("B", 21868, 71868)
    periods.respread()
    assert loud == [] and v.env_steps == 71868  # 50000..50211 taken twice, counted once
    learners.alive._set(0, False)  # B killed
    periods.respread()
    learners.alive._set(0, True)  # C's token: C's first status is still on its way
    periods.respread()
    assert loud == [] and v.t == 71868
    learners.steps(0, msgspec.structs.replace(status(0, "run", t=70000, env_steps=0), incarnation="C",
                                           resumed_at=70000, resumed_from="B", resumed_from_start=50000))
    assert v.t == 70000 and v.env_steps == 71868 and v.frontier() == 71868
    periods.respread()
    assert loud == []  # C runs to 100000: 28132 new steps past 71867, the budget spent once
    v.count("C", 30000, 100_000)
    assert v.env_steps == 100_000
    # A late word of B (crossing C's) changes neither where the learner is nor t_stop.
    v.count("B", 21868, 71868)
    periods.respread()
    assert v.t == 100_000 and loud == []


def test_a_resumed_chief_without_periods_spreads_t_stop_only_once_its_learners_are_back():
    # eso, drl: the first learner back must not get the whole rest of the budget for itself while the
    # others are still starting (its t_stop would go out, and back again a second later).
    from chief.methods.eso import ESO

    cfg = cfg_of(2, start_timeout=120.0)
    learners = learners_of(FakeSession(), 2, alive=[0])
    loud: list[Budget] = []
    periods = Periods(cfg, learners, ESO(), SimpleNamespace(period_row=lambda row: None), None, lambda g: None,
                      loud.append)
    periods.publish(Guide(period=0, t=0, best=-1, beta=1.0, params=params(), budget_seq=periods.set_t_stop(1500).seq))
    loud.clear()
    periods.expect_back({0, 1})
    for i in range(2):
        learners.steps(i, status(i, "run", t=400, env_steps=400))
    periods.respread()
    assert loud == []  # learner 1 not back yet: no t_stop for learner 0 alone
    learners.alive._set(1, True)
    periods.respread()
    assert loud == []  # both back: t_stop 1500 stands
    # One that never comes back: after --start-timeout the others spend its share.
    periods.expect_back({0, 1})
    learners.alive._set(1, False)
    periods._restored_at -= 121.0
    periods.respread()
    assert [g.t_stop for g in loud] == [400 + (3000 - 800)]
