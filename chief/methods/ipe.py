"""IPE (section 3): every period the chief adapts beta by eq. (2) and picks b; the guide carries
(k, b, beta, phi^b) and the learners i != b add the IPE term."""

from __future__ import annotations

from chief.logic import update_beta
from chief.methods.base import ChiefMethod


class IPE(ChiefMethod):
    periods = True
    adapts_beta = True

    def next_beta(self, beta: float, d_best: float, d_change: float, cfg) -> float:
        return update_beta(beta, d_best, d_change, cfg.d_search, cfg.rho, cfg.beta_min, cfg.beta_max)
