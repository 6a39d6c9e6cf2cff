"""Unit tests of chief/logic.py: eq. (2) beta update, eq. (3) period distances, best selection,
and the environment-step budget split."""

from __future__ import annotations

import math
from collections import deque

import pytest

from chief.logic import period_distances, select_best, stop_time_step, update_beta

D_SEARCH = 0.04  # paper values (section 4.1)
RHO = 2.0


# --- eq. (2) -------------------------------------------------------------------------------------
# threshold = max(rho * D_change, d_search); double if D_best >= 1.5 threshold,
# halve if D_best < threshold / 1.5, otherwise keep; clamp to [1e-3, 1e3].
#
# Hand arithmetic:
#   D_change = 0     -> threshold 0.04: double at >= 0.06, halve below 0.04/1.5 = 0.026666...
#   D_change = 0.01  -> rho*Dc = 0.02 < 0.04 (term inactive): same thresholds as above
#   D_change = 0.02  -> rho*Dc = 0.04 = d_search: same thresholds
#   D_change = 0.04  -> rho*Dc = 0.08 > 0.04 (active): double at >= 0.12, halve below 0.0533...
#   D_change = 0.05  -> rho*Dc = 0.10 > 0.04 (active): double at >= 0.15, halve below 0.0666...
BETA_CASES = [
    # beta, D_best, D_change, expected, what
    (1.0, 0.06, 0.0, 2.0, "D_best == 1.5*d_search exactly doubles (>= as in eq. 2)"),
    (1.0, 0.10, 0.0, 2.0, "well above 1.5*d_search doubles"),
    (1.0, 0.059, 0.0, 1.0, "just below 1.5*d_search: band, unchanged"),
    (1.0, 0.04, 0.0, 1.0, "D_best == d_search: band"),
    (1.0, 0.0267, 0.0, 1.0, "just above d_search/1.5 = 0.026667: band"),
    (1.0, 0.0266, 0.0, 0.5, "just below d_search/1.5 = 0.026667: halves"),
    (1.0, 0.0, 0.0, 0.5, "zero distance halves"),
    (0.25, 0.2, 0.0, 0.5, "doubling from a non-unit beta"),
    (3.0, 0.01, 0.0, 1.5, "halving from a non-unit beta"),
    # rho*D_change <= d_search: the term is invisible
    (1.0, 0.06, 0.01, 2.0, "inactive term (0.02 < 0.04): doubles at 0.06"),
    (1.0, 0.0266, 0.01, 0.5, "inactive term: halves below 0.026667"),
    (1.0, 0.04, 0.01, 1.0, "inactive term: band"),
    (1.0, 0.06, 0.02, 2.0, "rho*D_change == d_search: doubles at 0.06"),
    # rho*D_change > d_search: the term is active
    (1.0, 0.06, 0.05, 0.5, "active term, threshold 0.1: 0.06 < 0.0667 halves (would double without it)"),
    (1.0, 0.07, 0.05, 1.0, "active term: 0.0667 <= 0.07 < 0.15 band (would double without it)"),
    (1.0, 0.14, 0.05, 1.0, "active term: 0.14 < 0.15 band"),
    (1.0, 0.16, 0.05, 2.0, "active term: 0.16 >= 0.15 doubles"),
    (1.0, 0.12, 0.04, 2.0, "active term, threshold 0.08: D_best == 0.12 exactly doubles"),
    (1.0, 0.119, 0.04, 1.0, "active term: just below 0.12 band"),
    (1.0, 0.054, 0.04, 1.0, "active term: just above 0.08/1.5 = 0.05333 band"),
    (1.0, 0.053, 0.04, 0.5, "active term: just below 0.05333 halves"),
    # clamp
    (1e3, 1.0, 0.0, 1e3, "doubling at beta_max stays at beta_max"),
    (600.0, 1.0, 0.0, 1e3, "doubling past beta_max is clamped (1200 -> 1000)"),
    (1e3, 0.0, 0.0, 500.0, "halving from beta_max"),
    (1e-3, 0.0, 0.0, 1e-3, "halving at beta_min stays at beta_min"),
    (1.5e-3, 0.0, 0.0, 1e-3, "halving past beta_min is clamped (7.5e-4 -> 1e-3)"),
    (2e-3, 0.0, 0.0, 1e-3, "halving onto beta_min"),
    (1e-3, 1.0, 0.0, 2e-3, "doubling from beta_min"),
]


@pytest.mark.parametrize("beta,d_best,d_change,expected,what", BETA_CASES, ids=[c[4] for c in BETA_CASES])
def test_update_beta_table(beta, d_best, d_change, expected, what):
    got = update_beta(beta, d_best, d_change, D_SEARCH, RHO, beta_min=1e-3, beta_max=1e3)
    assert got == pytest.approx(expected, rel=1e-12, abs=0), what
    # the defaults are the same clamp
    assert update_beta(beta, d_best, d_change, D_SEARCH, RHO) == got


def test_update_beta_custom_clamp():
    assert update_beta(1.0, 1.0, 0.0, D_SEARCH, RHO, beta_min=0.1, beta_max=1.5) == 1.5
    assert update_beta(0.15, 0.0, 0.0, D_SEARCH, RHO, beta_min=0.1, beta_max=1.5) == 0.1
    # a beta outside the range in the band is brought back into it
    assert update_beta(5.0, 0.04, 0.0, D_SEARCH, RHO, beta_min=0.1, beta_max=1.5) == 1.5


def test_update_beta_rho_scales_the_change_term():
    # rho = 4: 4 * 0.02 = 0.08 > 0.04 -> threshold 0.08: 0.1 is in the band [0.0533, 0.12)
    assert update_beta(1.0, 0.1, 0.02, D_SEARCH, 4.0) == 1.0
    # rho = 2: 0.04 -> threshold 0.04: 0.1 >= 0.06 doubles
    assert update_beta(1.0, 0.1, 0.02, D_SEARCH, 2.0) == 2.0


# --- eq. (3) -------------------------------------------------------------------------------------

def test_period_distances_mean_over_non_best_and_change_of_best():
    d_best, d_change = period_distances({0: 0.1, 1: 0.2, 2: 0.3, 3: 0.05}, best=3)
    assert d_best == pytest.approx((0.1 + 0.2 + 0.3) / 3)
    assert d_change == 0.05


def test_period_distances_best_in_the_middle():
    d_best, d_change = period_distances({0: 0.4, 1: 7.0, 2: 0.2}, best=1)
    assert d_best == pytest.approx(0.3)
    assert d_change == 7.0


def test_period_distances_no_best():
    d_best, d_change = period_distances({0: 0.1, 1: 0.3, 2: 0.2, 3: 0.4}, best=-1)
    assert d_change is None
    assert d_best == pytest.approx(0.25)


def test_period_distances_only_best_reported():
    d_best, d_change = period_distances({2: 0.07}, best=2)
    assert d_best is None
    assert d_change == 0.07


def test_period_distances_best_did_not_report():
    d_best, d_change = period_distances({0: 0.1, 1: 0.2}, best=3)
    assert d_best == pytest.approx(0.15)
    assert d_change is None


def test_period_distances_empty():
    assert period_distances({}, best=0) == (None, None)


# --- best selection ------------------------------------------------------------------------------

def test_select_best_fewer_than_e_r_judged_on_what_they_have():
    # learner 0 has one episode of 100 (mean 100); learner 1 has ten of 50
    recent = {0: [100.0], 1: [50.0] * 10}
    assert select_best(recent, [0, 1], recent_episodes=10, fallback=1) == 0
    recent = {0: [1.0, 2.0, 3.0], 1: [10.0]}
    assert select_best(recent, [0, 1], recent_episodes=5, fallback=0) == 1


def test_select_best_only_last_e_r_count():
    # learner 0: [1000, 1, 1] -> last 2 have mean 1 (all 3 would have mean 334); learner 1: mean 5
    recent = {0: [1000.0, 1.0, 1.0], 1: [5.0, 5.0]}
    assert select_best(recent, [0, 1], recent_episodes=2, fallback=0) == 1
    # with E_r = 3 the old high reward counts again
    assert select_best(recent, [0, 1], recent_episodes=3, fallback=1) == 0


def test_select_best_accepts_deques():
    recent = {0: deque([9.0, 0.0], maxlen=5), 1: deque([4.0], maxlen=5)}
    assert select_best(recent, [0, 1], recent_episodes=1, fallback=0) == 1


def test_select_best_learner_without_episodes_cannot_win():
    # learner 0 has none (empty list), 2 is absent; 1 has a negative mean but still wins
    recent = {0: [], 1: [-100.0]}
    assert select_best(recent, [0, 1, 2], recent_episodes=10, fallback=0) == 1
    assert select_best(recent, [0, 1, 2], recent_episodes=10, fallback=2) == 1


def test_select_best_ties_go_to_lowest_id():
    recent = {0: [5.0], 1: [5.0], 2: [3.0]}
    assert select_best(recent, [0, 1, 2], recent_episodes=10, fallback=2) == 0
    assert select_best(recent, [2, 1, 0], recent_episodes=10, fallback=2) == 0
    recent = {1: [4.0, 6.0], 3: [5.0], 0: []}
    assert select_best(recent, {3, 1, 0}, recent_episodes=10, fallback=3) == 1


def test_select_best_no_episodes_returns_fallback():
    assert select_best({}, [0, 1, 2], recent_episodes=10, fallback=2) == 2
    assert select_best({0: [], 1: []}, [0, 1], recent_episodes=10, fallback=1) == 1
    assert select_best({}, [0, 1], recent_episodes=10, fallback=-1) == -1


def test_select_best_candidates_restrict_the_choice():
    recent = {0: [100.0], 1: [50.0], 2: [10.0]}
    assert select_best(recent, [0, 1, 2], recent_episodes=10, fallback=2) == 0
    assert select_best(recent, [1, 2], recent_episodes=10, fallback=2) == 1
    assert select_best(recent, [2], recent_episodes=10, fallback=0) == 2
    assert select_best(recent, [], recent_episodes=10, fallback=1) == 1
    assert select_best(recent, iter([2, 1]), recent_episodes=10, fallback=2) == 1


# --- budget split --------------------------------------------------------------------------------

def test_stop_time_step_initial_split():
    assert stop_time_step(period_t=0, env_steps_done=0, budget=20000, alive=4) == 5000


def test_stop_time_step_after_a_learner_died():
    # one of 4 died at t = 1000 with 4000 steps done: 16000 left over 3 -> ceil(5333.33) = 5334
    assert stop_time_step(1000, 4000, 20000, 3) == 1000 + math.ceil(16000 / 3) == 6334


def test_stop_time_step_exact_and_rounded_up():
    assert stop_time_step(1000, 4000, 19000, 3) == 6000  # 15000 / 3 exactly
    assert stop_time_step(0, 0, 10, 4) == 3  # ceil(2.5)
    assert stop_time_step(7, 0, 1, 4) == 8


@pytest.mark.parametrize("period_t,done,budget,alive", [
    (0, 0, 20000, 4), (1000, 4000, 20000, 3), (250, 1000, 1_000_000, 2), (123, 77, 1001, 7),
])
def test_stop_time_step_spends_the_budget(period_t, done, budget, alive):
    stop = stop_time_step(period_t, done, budget, alive)
    spent = done + alive * (stop - period_t)
    assert budget <= spent < budget + alive


def test_stop_time_step_budget_spent():
    assert stop_time_step(500, 20000, 20000, 4) == 500
    assert stop_time_step(500, 25000, 20000, 4) == 500
    assert stop_time_step(500, 100, 20000, 0) == 500


def test_committed_steps_counts_finished_learners_in_full():
    from chief.logic import committed_steps

    # Asynchronous mode, period 19 of M = 50 processed late: learner 0 already finished at t = 1000,
    # learner 1 reported 950 and runs on. The rest of a 2000-step budget is learner 1's alone.
    last_heard = {0: 1000, 1: 980}
    at_report = {0: 950, 1: 950}
    done = committed_steps(last_heard, at_report, running={1})
    assert done == 1950
    assert stop_time_step(950, done, 2000, alive=1) == 1000
    # With both running, both count at their report; a learner without a report counts as last heard.
    assert committed_steps(last_heard, at_report, running={0, 1}) == 1900
    assert committed_steps(last_heard, {1: 950}, running={0, 1}) == 1950


def test_a_learner_resumed_from_its_checkpoint_adds_the_steps_its_predecessor_took_unheard():
    import collections

    from chief.learners import LearnerView

    v = LearnerView(recent=collections.deque(maxlen=10))
    v.count("old", 433, 433)  # the last the chief heard of the first process
    v.count("new", 0, 439)  # its successor went on from its checkpoint at t = 439
    v.resumed("new", 439, "old", 0)
    v.count("new", 161, 600)
    assert v.env_steps == 600 and v.steps_at(600, "new") == 600
    v.resumed("new", 439, "old", 0)  # once
    assert v.env_steps == 600
    # A successor that went on from an older checkpoint redoes steps: a time step taken twice counts
    # once (the distinct steps, 0..599), and so does the curve's x at any t.
    w = LearnerView(recent=collections.deque(maxlen=10))
    w.count("old", 433, 433)
    w.count("new", 0, 400)
    w.resumed("new", 400, "old", 0)
    w.count("new", 200, 600)
    assert w.env_steps == 600 and w.steps_at(433, "new") == 433 and w.steps_at(600, "new") == 600
    assert sum(w.steps.values()) == 633  # the steps each process took, as D holds them


def test_the_steps_d_holds_of_a_killed_learner_past_the_chief_last_word_count_once():
    import collections

    from chief.learners import LearnerView

    # A's last status was at t = 433; it took 12 steps more (to t = 445, all in D) and was killed. Its
    # successor B went on from A's checkpoint at t = 400 and, before its first transition, heard from
    # the server that D holds A's up to t = 445 (Steps.held_t).
    v = LearnerView(recent=collections.deque(maxlen=10))
    v.count("A", 433, 433)
    v.sent["A"] = 433
    v.count("B", 0, 400)
    v.resumed("B", 400, "A", 0)
    assert v.env_steps == 433 and v.promised() == 400
    v.held("A", 445)
    assert v.env_steps == 445 and v.promised() == 445
    v.count("B", 100, 500)
    v.sent["B"] = 100
    v.held("A", 445)  # every status of B says it again
    # D holds both takes of 400..444 (545 transitions); the distinct steps are 0..499.
    assert v.env_steps == 500 and v.promised() == 545 and v.steps_at(500, "B") == 500
    # A server back from a snapshot older than the checkpoint holds less: the checkpoint's resend fills
    # D up to t = 400, and nothing changes.
    w = LearnerView(recent=collections.deque(maxlen=10))
    w.count("A", 433, 433)
    w.sent["A"] = 433
    w.count("B", 0, 400)
    w.resumed("B", 400, "A", 0)
    w.held("A", 390)
    assert w.env_steps == 433 and w.promised() == 400
    # An incarnation the chief never heard of has no start to count from.
    w.held("Z", 10_000)
    assert w.env_steps == 433 and "Z" not in w.steps


def test_the_transitions_promised_to_d_stop_where_a_successor_went_on_from_its_checkpoint():
    import collections

    from chief.learners import LearnerView

    # The grid's TD3 seed 1, as its chief heard it: A took t = 0..53168 and checkpointed at a Ctrl-C;
    # B went on from 53169 and sent up to t = 71511 before everything was killed hard; C went on from
    # B's checkpoint at t = 70000 (it resent B's 67572..69999 the snapshot lacked) and ran to 100000.
    v = LearnerView(recent=collections.deque(maxlen=10))
    v.count("A", 53169, 53169)
    v.sent["A"] = 53169
    v.count("B", 71512 - 53169, 71512)
    v.resumed("B", 53169, "A", 0)
    v.sent["B"] = 71512 - 53169
    assert v.promised() == 71512  # nothing rewound yet: every transition sent is owed
    v.count("C", 0, 70000)
    v.resumed("C", 70000, "B", 53169)
    v.count("C", 30000, 100000)
    v.sent["C"] = 30000  # new transitions only: the resent ones are B's
    # B's 1,512 transitions from t = 70000 on are taken again by C: D owes one per time step, 100000.
    assert sum(v.sent.values()) == 101512 and v.promised() == 100000
    # The chief's last word of a process can be older than its checkpoint: what is owed before the
    # checkpoint is what the successor's resend completes, not what the chief heard was sent.
    v.sent["B"] = 70000 - 53169 - 7
    assert v.promised() == 100000
    # A successor from an older checkpoint than its predecessor's start voids all of that one.
    w = LearnerView(recent=collections.deque(maxlen=10))
    w.count("A", 500, 500)
    w.sent["A"] = 500
    w.count("B", 300, 700)
    w.resumed("B", 400, "A", 0)
    w.sent["B"] = 300
    w.count("C", 0, 350)
    w.resumed("C", 350, "A", 0)  # A's to 349 stand; B (from 400) is redone entirely
    w.sent["C"] = 0
    assert w.caps == {"A": 350, "B": 0} and w.promised() == 350


@pytest.mark.parametrize("a_took, a_sent, b_took, b_held, c_took", [
    # A took 336 steps and died before its first checkpoint; B started again from t = 0 (the run was still
    # at guide 0), checkpointed at 2000 and died at 3670; C went on from B's checkpoint. D owes A's 336
    # (it sent them), B's up to 3670, and C's own: not 2000 of A's (seen in a chaos run).
    (336, 336, 3600, 3670, 1000),
    # Another chaos run: A had sent 314 of its 322 steps when it was killed, the last 8 in the group it was
    # gathering (sent every 50 ms). D owes A's 314, not the 8 that no process sent (B took those time
    # steps again).
    (322, 314, 3102, 3102, 12526),
])
def test_an_incarnation_killed_before_any_checkpoint_owes_what_it_sent(a_took, a_sent, b_took, b_held, c_took):
    import collections

    from chief.learners import LearnerView

    v = LearnerView(recent=collections.deque(maxlen=10))
    v.count("A", a_took, a_took)
    v.sent["A"] = a_sent
    v.count("B", b_took, b_took)
    v.sent["B"] = b_took - 5
    v.count("C", 0, 2000)
    v.resumed("C", 2000, "B", 0)
    v.held("B", b_held)
    assert v.caps == {"A": a_sent, "B": b_held} and v.steps == {"A": a_took, "B": b_held, "C": 0}
    v.count("C", c_took, 2000 + c_took)
    v.sent["C"] = c_took
    assert v.promised() == a_sent + b_held + c_took


def test_a_restored_chief_keeps_what_d_owes_of_incarnations_a_successor_went_on_from():
    import collections
    import json

    from chief.learners import LearnerView

    # B went on from A's checkpoint at 400 after A and the server died together: D owes A's steps up to
    # 400 only. A chief restored from a checkpoint written after that must owe the same.
    v = LearnerView(recent=collections.deque(maxlen=10))
    v.count("A", 433, 433)
    v.sent["A"] = 433
    v.count("B", 100, 500)
    v.sent["B"] = 100
    v.resumed("B", 400, "A", 0)
    assert v.promised() == 500
    w = LearnerView(recent=collections.deque(maxlen=10))
    w.load_state_dict(json.loads(json.dumps(v.state_dict())))  # as the checkpoint's state.json holds it
    assert w.caps == {"A": 400} and w.promised() == 500
    w.resumed("B", 400, "A", 0)  # credited already: nothing changes
    assert w.promised() == 500 and w.newest == "B"
