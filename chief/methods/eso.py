"""Experience sharing only (section 4.3): nothing is exchanged until the end, when the chief names the
best learner (the E_r rule). The defaults."""

from __future__ import annotations

from chief.methods.base import ChiefMethod


class ESO(ChiefMethod):
    pass
