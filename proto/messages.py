"""The run's messages, one definition each: a msgspec Struct whose types say what a field may hold, and
where types cannot say it, its `check()` (proto/codec.py decodes them; proto/README.md describes them).

Every message is a msgpack map {"kind": KIND, "v": 3, <field>: <value>, ...}; arrays travel as
{"dtype", "shape", "data"}. The rows of D have one layout, proto/rows.py's.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec
import numpy as np

from proto.codec import MAX_ITEMS, Count, DecodeError, Finite, Message, Text, finite

MAX_GROUP = 1024
"""Transitions one Transitions message may carry (a learner sends at most learner/experience.py's GROUP_MAX)."""
MAX_SAMPLE_TRANSITIONS = 1 << 16
"""batches x batch_size of one sample request (Hopper: ~8 MB of reply)."""
Params = Annotated[dict[str, np.ndarray], msgspec.Meta(max_length=256)]
Floats = Annotated[list[Finite], msgspec.Meta(max_length=MAX_ITEMS)]
Counts = Annotated[dict[Text, int], msgspec.Meta(max_length=MAX_ITEMS)]
Seq = Annotated[int, msgspec.Meta(ge=1)]


def _finite_params(kind: str, params: dict[str, np.ndarray]) -> None:
    for k, a in params.items():
        finite(kind, f"params.{k}", a)


# --- learner -> replay ---------------------------------------------------------------------------

class Transitions(Message, tag="transitions"):
    """Environment steps t, t + 1, ..., t + n - 1 of learner `learner`, one row each as D stores them
    (proto/rows.py), plus each step's truncation flag. A learner sends its steps in small groups, so that
    the server decodes, checks and inserts a group at a time (learner/experience.py says when one goes).
    The rows' values (finite, a terminated column of 0 or 1) are checked by `check_rows`, which the
    replay server runs on a drain's groups at once."""

    learner: int
    t: int
    rows: np.ndarray
    truncated: np.ndarray
    incarnation: Text = ""
    """Random id of the learner process: the server drops a step it already holds (same incarnation, t
    not above the last it took), so that a learner may send again what a lapse lost."""

    @property
    def t_last(self) -> int:
        return self.t + len(self.rows) - 1

    def check(self) -> None:
        r = self.rows
        if r.ndim != 2 or r.dtype != np.float32 or not 1 <= r.shape[0] <= MAX_GROUP or r.shape[1] < 5:
            raise DecodeError(self.KIND, f"rows must be float32 [1..{MAX_GROUP}, width >= 5], got {r.dtype} {r.shape}")
        if self.truncated.dtype != np.bool_ or self.truncated.shape != (r.shape[0],):
            raise DecodeError(self.KIND, "truncated must be one bool per row")

    @classmethod
    def check_rows(cls, rows: np.ndarray) -> None:
        """Rows [n, width] of any number of groups: finite numbers within float32, terminated 0 or 1."""
        finite(cls.KIND, "rows", rows)
        done = rows[:, -1]
        if np.count_nonzero(done) != np.count_nonzero(done == 1.0):  # NaN is non-zero and not one
            raise DecodeError(cls.KIND, "the terminated column must hold 0 or 1")


class SampleRequest(Message, tag="sample_request"):
    """Ask the replay server for `batches` uniform mini-batches of `batch_size` transitions."""

    learner: int
    batches: Annotated[int, msgspec.Meta(ge=1, le=1024)]
    batch_size: Annotated[int, msgspec.Meta(ge=1, le=65536)]

    def check(self) -> None:
        if self.batches * self.batch_size > MAX_SAMPLE_TRANSITIONS:
            raise DecodeError(self.KIND, f"batches {self.batches} x batch_size {self.batch_size} out of range "
                              f"(at most {MAX_SAMPLE_TRANSITIONS} transitions a reply)")


class SampleReply(Message, tag="sample_reply"):
    """k mini-batches of B transitions as D stores them: rows [k, B, width] (proto/rows.py), obs of
    `obs_dim`; `size`: D's size when they were drawn."""

    size: Count
    obs_dim: Annotated[int, msgspec.Meta(ge=1)]
    rows: np.ndarray

    @property
    def act_dim(self) -> int:
        return self.rows.shape[-1] - 2 * self.obs_dim - 2

    def check(self) -> None:
        if self.rows.dtype != np.float32 or self.rows.ndim != 3:
            raise DecodeError(self.KIND, f"rows must be float32 [k, B, width], got {self.rows.dtype} {self.rows.shape}")
        if self.act_dim < 1:
            raise DecodeError(self.KIND, f"rows of width {self.rows.shape[-1]} cannot hold obs of {self.obs_dim}, "
                              "an action, a reward and next_obs")
        finite(self.KIND, "rows", self.rows)


# --- learner -> chief ----------------------------------------------------------------------------

class EpisodeReward(Message, tag="episode"):
    """An episode of learner `learner` ended at time step `t` with return `reward`."""

    learner: int
    t: int
    episode: int
    reward: Finite
    length: int


class DistanceReport(Message, tag="report"):
    """At t = period * M: E_{s~D}[D(pi^i(s), pi^b(s))] against the reference phi^b of guide `ref_period`
    (eq. 3, 4)."""

    learner: int
    period: int
    t: int
    ref_period: int
    distance: Finite
    env_steps: int
    updates: int
    incarnation: Text = ""


class EvalResult(Message, tag="eval"):
    """Deterministic evaluation of learner `learner`'s policy at `env_steps` (section 4.2)."""

    learner: int
    index: int
    t: int
    env_steps: int
    mean_return: Finite
    returns: Floats
    params: Params = msgspec.field(default_factory=dict)
    """phi as it was evaluated (the chief writes the run's policy files from it: chief/exports.py)."""
    seed: int = 0
    """Episode e of the evaluation was reset with seed + e."""

    def check(self) -> None:
        _finite_params(self.KIND, self.params)


class LearnerStatus(Message, tag="learner_status"):
    """Periodic status of one learner: what the watcher shows. Nothing of the run's accounting (the
    budget, t_stop, the curve) reads it: that is `Steps`."""

    learner: int
    t: int
    env_steps: int
    episodes: int
    updates: int
    updates_per_s: Finite
    steps_per_s: Finite
    transitions_sent: int
    guide_period: int
    last_reward: Finite | None = None
    last_eval: Finite | None = None
    phase: Text = "run"
    """'wait' (at the barrier or start), 'run', 'done'."""
    incarnation: Text = ""
    rejected: Counts = msgspec.field(default_factory=dict)
    """Malformed messages this learner dropped, per kind."""
    evals: int = 0
    """Evaluation results this process has published (results sent again not counted)."""
    update_s: Finite = 0.0
    """Seconds this process has spent inside gradient updates (its share of the wall time: how busy it is)."""


class Steps(Message, tag="steps"):
    """One learner process's step accounting (docs/design.md, "Accounting"): what the budget, t_stop and
    the curve's environment steps are worked out from. Each is the whole of it, not a change: a later
    `seq` of one incarnation replaces an earlier one, so a duplicate or a late one changes nothing. Sent
    when it changes (at once for a change of phase, evaluation or resume point; at most every
    --status-period s while only t moves) and again until the chief's `StepsAck` of its seq arrives."""

    learner: int
    incarnation: Text
    """Random id of the learner process: a restarted learner's steps add to its predecessor's."""
    seq: Seq
    born: Finite
    """When this process started (wall clock, s since the epoch): of a learner's processes, the one born
    last is the one that runs now. The learners' hosts must agree on the time to within a restart (NTP)."""
    t: int
    env_steps: Count
    """Environment steps this process has taken (it starts at 0, at whatever t it starts)."""
    transitions_sent: Count
    eval_index: Count = 0
    """The index of the newest evaluation result this learner has published (0: none), kept across its
    restarts. Results go out in index order: a chief that holds this one holds every one it announces, and
    waits for it before it writes the curve's last rows."""
    eval_from: Count = 0
    """This process publishes the evaluations after this index, in index order (those up to it are its
    predecessors' or nobody's): a row waits for each of them."""
    done: bool = False
    """At its t_stop, its evaluations published: it waits for the chief's word."""
    resumed_at: int = -1
    """The t of the checkpoint this process went on from (-1: none)."""
    resumed_from: Text = ""
    resumed_from_start: int = -1
    """The incarnation that wrote that checkpoint, and the t it began at: it took every step from there up
    to `resumed_at`, also those the chief had not heard of when it ended."""
    held_incarnation: Text = ""
    held_t: int = -1
    """A resumed process: the incarnation of this learner whose transitions D held last when it resumed
    (before it sent any), and the last t of it there (-1: none). That one took every step up to it."""
    budget_seq: Count = 0
    """The seq of the newest `budget` it holds (0: none yet): the chief sends the budget again until it is
    the newest."""

    def check(self) -> None:
        if self.t < self.env_steps:
            raise DecodeError(self.KIND, f"env_steps {self.env_steps} above t {self.t}")


class EvalAck(Message, tag="eval_ack"):
    """The chief holds learner `learner`'s evaluation result `index` for good (in curve.csv or in its
    checkpoint): the learner stops keeping it to send again."""

    learner: int
    index: Count


class StepsAck(Message, tag="steps_ack"):
    """The chief has learner `learner`'s `Steps` of `incarnation` up to `seq`: it stops sending them."""

    learner: int
    incarnation: Text
    seq: Seq


class TrainStats(Message, tag="train_stats"):
    """Learner `learner`'s training statistics over the updates since its previous TrainStats, sent at
    every t = kM after updates began: the mean of each value its algorithm's update returns."""

    learner: int
    t: int
    updates: int
    """Updates this process has done in all (the statistics cover those since the previous message)."""
    updates_per_s: Finite
    means: Annotated[dict[Text, Finite], msgspec.Meta(max_length=256)]
    """Slash-named means, e.g. loss/critic, loss/policy, q, ipe/distance (TD3); alpha (SAC v2)."""
    incarnation: Text = ""


class PolicyReply(Message, tag="policy"):
    """Learner `learner`'s policy parameters phi^i (state-dict order), snapshotted at time step `t`."""

    learner: int
    t: int
    period: int
    params: Params

    def check(self) -> None:
        _finite_params(self.KIND, self.params)


# --- chief -> everyone ---------------------------------------------------------------------------

class Guide(Message, tag="guide"):
    """Guide k: the best learner b, beta and phi^b for period k+1 (section 3; docs/design.md, "The period
    protocol", step 4). `best` is -1 for guide 0 (before any selection: phi^b is the common
    initialisation, Algorithm 1 line 1). The time step to stop at is the `budget`'s: `budget_seq` is the
    seq of the budget in force from this guide on, which a learner holds before it goes on."""

    period: int
    t: int
    best: int
    beta: Finite
    params: Params
    budget_seq: Seq
    d_best: Finite | None = None
    d_change: Finite | None = None

    def check(self) -> None:
        _finite_params(self.KIND, self.params)


class Budget(Message, tag="budget"):
    """The time step at which every learner stops: the chief moves it when the running learners change,
    so that the run still spends its environment-step budget (docs/design.md, "Budget"). A later `seq`
    replaces an earlier one; the chief sends it again until every live learner's `steps` says it holds
    it (`budget_seq`), and answers queries on the same key with it."""

    t_stop: int
    seq: Seq


class Control(Message, tag="control"):
    """`exit`: the run is over; `expected_transitions` tells the replay server what must have arrived."""

    command: Literal["exit"]
    reason: Text = ""
    expected_transitions: int = 0


class LearnerRow(msgspec.Struct, forbid_unknown_fields=True):
    """One learner's line in the chief's status."""

    learner: int
    alive: bool
    t: int
    env_steps: int
    last_reward: Finite | None
    mean_reward: Finite | None
    episodes: int
    updates_per_s: Finite
    last_eval: Finite | None
    phase: Text


class ChiefStatus(Message, tag="chief_status"):
    """The chief's view of the run, published every --status-period seconds (0.5 s)."""

    period: int
    t: int
    env_steps: int
    env_steps_budget: int
    beta: Finite
    best: int
    learners: Annotated[list[LearnerRow], msgspec.Meta(max_length=MAX_ITEMS)]
    d_best: Finite | None = None
    d_change: Finite | None = None
    best_eval: Finite | None = None
    elapsed_s: Finite = 0.0
    phase: Text = "run"
    """'start' (waiting for learners), 'run', 'done'."""
    rejected: Counts = msgspec.field(default_factory=dict)
    """Malformed messages the chief dropped, per kind."""
    curve: Annotated[list[Annotated[list[Finite], msgspec.Meta(min_length=3, max_length=3)]],
                     msgspec.Meta(max_length=1024)] = msgspec.field(default_factory=list)
    """The run's last (up to 60) curve.csv rows, oldest first: [environment steps, max return over learners,
    mean return over learners] (what the watcher's charts show)."""
    betas: Annotated[list[Finite], msgspec.Meta(max_length=1024)] = msgspec.field(default_factory=list)
    """beta of the last (up to 60) period steps, oldest first."""
    t_stop: int = -1
    """The budget's time step to stop at now (-1 before the run starts)."""


class RunIdentity(Message, tag="run_identity"):
    """The chief's reply on `chief/identity`: the run's configuration without each process's own fields
    (RunConfig.run_fields) and its digest. A learner whose own differ refuses to join."""

    digest: Text
    config: Annotated[dict[Text, Any], msgspec.Meta(max_length=1024)]


class ReplayStatus(Message, tag="replay_status"):
    """The replay server's counters."""

    size: int
    capacity: int
    inserts: int
    sample_requests: int
    batches_served: int
    insert_rate: Finite
    sample_rate: Finite
    rejected: Counts = msgspec.field(default_factory=dict)
    obs_dim: int = 0
    act_dim: int = 0
    phase: Text = "run"
    received: Counts = msgspec.field(default_factory=dict)
    """Per learner id: the last t taken from its current incarnation (`incarnations`)."""
    durable: Counts = msgspec.field(default_factory=dict)
    """Per learner id: the last t of that incarnation in the last complete snapshot of D (what a crash of the
    server cannot lose; `received` when snapshots are off). A learner keeps what it sent after it, to send
    again to a server restarted from that snapshot."""
    incarnations: Annotated[dict[Text, Text], msgspec.Meta(max_length=MAX_ITEMS)] = msgspec.field(
        default_factory=dict)
    duplicates: int = 0
    """Transitions dropped because D already held them (sent again after a lapse)."""


for _cls in Message.__subclasses__():
    _cls.KIND = _cls.__struct_config__.tag  # type: ignore[assignment]
