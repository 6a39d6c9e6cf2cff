"""A new parallel method added by the steps of docs/design.md, "Adding a parallel method", and no
other file: in a copy of the code, a toy method (IPE with b drawn at random) is registered and run,
distributed over Zenoh and in lock-step (--serial)."""

from __future__ import annotations

import json
import random
import re
import shutil
import subprocess

import pytest
from conftest import ROOT, SMALL_RUN, end_of, finish

pytestmark = pytest.mark.slow  # real runs: left out of the quick loop (pytest -m "not slow")

LEARNER_SIDE = '''"""A toy method: IPE, whose best learner the chief draws at random."""

from learner.methods.ipe import IPE


class Toy(IPE):
    """The learner's side is IPE's: the IPE term for every i != b."""
'''
CHIEF_SIDE = '''"""A toy method: IPE with b drawn at random each period (seeded by the period)."""

import random

from chief.methods.ipe import IPE


class Toy(IPE):
    def choose_best(self, period: int, candidates: set[int], by_reward: int) -> int:
        return random.Random(period).choice(sorted(candidates))
'''


def _register(registry: str, module: str) -> str:
    """Step 3: one import and one entry in a registry."""
    text = re.sub(r'("single": Single)}', r'\1, "toy": Toy}', registry)
    return text.replace("\nMETHODS", f"from {module} import Toy\n\nMETHODS", 1)


@pytest.fixture(scope="module")
def checkout(tmp_path_factory):
    """A copy of the code with the toy method added, using this checkout's virtualenv."""
    root = tmp_path_factory.mktemp("checkout")
    for name in ("chief", "learner", "proto", "replay", "deploy", "experiments"):
        shutil.copytree(ROOT / name, root / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "constraints.txt"):
        shutil.copy(ROOT / name, root / name)
    (root / ".venv").symlink_to(ROOT / ".venv")
    # Steps 1 and 2: the method's two sides.
    (root / "learner/methods/toy.py").write_text(LEARNER_SIDE)
    (root / "chief/methods/toy.py").write_text(CHIEF_SIDE)
    # Step 3: the registries.
    for side in ("learner", "chief"):
        path = root / side / "methods/__init__.py"
        path.write_text(_register(path.read_text(), f"{side}.methods.toy"))
    # Step 4: the flag's choices and its help text.
    config = root / "proto/config.py"
    text = config.read_text()
    assert 'Literal["ipe", "reload", "eso", "drl", "single"]' in text
    text = text.replace('Literal["ipe", "reload", "eso", "drl", "single"]',
                        'Literal["ipe", "reload", "eso", "drl", "single", "toy"]')
    config.write_text(text.replace("single (one learner", "toy (IPE, b at random), single (one learner", 1))
    return root


@pytest.mark.parametrize("mode", ["distributed", "serial"])
def test_a_method_added_by_the_documented_steps_runs(checkout, tmp_path, mode):
    args = ["--method", "toy", "--learners", "2", "--env-steps", "1500", "--run", "toy", "--run-dir", str(tmp_path),
            *SMALL_RUN, *(["--serial"] if mode == "serial" else [])]
    p = subprocess.Popen(["bash", str(checkout / "deploy/local.sh"), *args], cwd=checkout, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    code, out = finish(p, timeout=400)
    assert code == 0, out[-3000:]
    assert end_of(tmp_path / "toy")["env_steps"] == 1500
    rows = [json.loads(line) for line in (tmp_path / "toy" / "periods.jsonl").read_text().splitlines()]
    assert len(rows) == 1500 // 2 // 50  # a period step at every kM from T_initial = M on
    # b as the toy method draws it, not by the E_r rule; beta by eq. (2) as IPE's.
    assert [r["best"] for r in rows] == [random.Random(r["period"]).choice([0, 1]) for r in rows]
    assert len({r["best"] for r in rows}) == 2
    assert json.loads((tmp_path / "toy" / "config.json").read_text())["method"] == "toy"
