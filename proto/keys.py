"""Every Zenoh key expression of a run. No other module spells a key.

All keys of run R live under ``ipe/R/`` so that two runs on one Zenoh network never cross.
proto/README.md documents each one.
"""

from __future__ import annotations

ROOT = "ipe"


class Keys:
    """Key builders for one run."""

    def __init__(self, run: str):
        self.run = run
        self.prefix = f"{ROOT}/{run}"

    # learner -> replay
    def transitions(self, i: int | str = "*") -> str:
        return f"{self.prefix}/transitions/{i}"

    # replay
    @property
    def replay_sample(self) -> str:
        return f"{self.prefix}/replay/sample"

    @property
    def replay_status(self) -> str:
        return f"{self.prefix}/replay/status"

    # learner -> chief
    def episode(self, i: int | str = "*") -> str:
        return f"{self.prefix}/learner/{i}/episode"

    def report(self, i: int | str = "*") -> str:
        return f"{self.prefix}/learner/{i}/report"

    def evaluation(self, i: int | str = "*") -> str:
        return f"{self.prefix}/learner/{i}/eval"

    def learner_status(self, i: int | str = "*") -> str:
        return f"{self.prefix}/learner/{i}/status"

    def steps(self, i: int | str = "*") -> str:
        """Its step accounting (Steps), acknowledged on `steps_ack(i)`."""
        return f"{self.prefix}/learner/{i}/steps"

    def train_stats(self, i: int | str = "*") -> str:
        return f"{self.prefix}/learner/{i}/stats"

    def policy(self, i: int | str) -> str:
        return f"{self.prefix}/learner/{i}/policy"

    @property
    def drl_policy(self) -> str:
        """--method drl: learner 0's policy, published for its actors."""
        return f"{self.prefix}/drl/policy"

    # chief
    @property
    def guide(self) -> str:
        return f"{self.prefix}/chief/guide"

    @property
    def budget(self) -> str:
        """Published and queryable: the current Budget."""
        return f"{self.prefix}/chief/budget"

    @property
    def chief_status(self) -> str:
        return f"{self.prefix}/chief/status"

    def eval_ack(self, i: int | str) -> str:
        return f"{self.prefix}/chief/eval_ack/{i}"

    def steps_ack(self, i: int | str) -> str:
        return f"{self.prefix}/chief/steps_ack/{i}"

    @property
    def control(self) -> str:
        return f"{self.prefix}/chief/control"

    @property
    def identity(self) -> str:
        """Queryable: the run's configuration, which a joining learner compares with its own."""
        return f"{self.prefix}/chief/identity"

    # liveliness tokens
    def alive(self, role: str, i: int | str = 0) -> str:
        return f"{self.prefix}/alive/{role}/{i}"

    def alive_all(self, role: str) -> str:
        return f"{self.prefix}/alive/{role}/*"

    @staticmethod
    def last_chunk_int(key: str, index_from_end: int) -> int | None:
        """The integer chunk at position -index_from_end of a key (e.g. a learner id), or None."""
        parts = str(key).split("/")
        try:
            return int(parts[-index_from_end])
        except (IndexError, ValueError):
            return None
