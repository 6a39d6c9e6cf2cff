"""The benchmark runs end to end in its tiny configuration and its table has every row.

No timing is asserted: only that every measurement produced a finite, positive figure.
"""

from __future__ import annotations

import json
import math
import subprocess

import pytest
from conftest import PY, ROOT

pytestmark = pytest.mark.slow  # a real run or more: left out of the quick loop (pytest -m "not slow")


def test_quick_benchmark_writes_every_row(tmp_path):
    out, raw = tmp_path / "RESULTS.md", tmp_path / "results.json"
    p = subprocess.run([PY, "-m", "bench", "--quick", "--out", str(out), "--json-out", str(raw)], cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-4000:]
    md = out.read_text()
    assert md == p.stdout  # what it prints is what it writes
    res = json.loads(raw.read_text())

    def positive(x) -> bool:
        return isinstance(x, (int, float)) and math.isfinite(x) and x > 0

    # 1. in-system against tight loop, with a ratio (the quick configuration runs one of the two
    # configurations: the one row 2 compares SB3 with).
    assert set(res["learner"]["runs"]) == {"1 update per time step"}
    r = res["learner"]["runs"]["1 update per time step"]
    assert len(r["tight"]) == len(r["system"]) == 1 and all(map(positive, r["tight"] + r["system"]))
    assert "| 1 update per time step |" in md
    assert md.count("| >= 0.95: ") == 1
    # 2. the peer: SB3 is part of the set-up, so it is measured, full loop and train-only.
    assert res["learner"]["peer"] is True
    assert all(map(positive, res["learner"]["sb3"]["learn"] + res["learner"]["sb3"]["train"]))
    assert "| full loop: SB3 `learn`" in md and "| tight loop: SB3 `train`" in md
    # 3. the replay server: inserts for both shapes, sampling for every env x B x mode.
    rp = res["replay"]
    assert {r["env"] for r in rp["inserts"]} == {"Hopper-v5", "Ant-v5"}
    assert all(r["lost"] == 0 and positive(r["inserts_per_s"]) for r in rp["inserts"])
    combos = {(r["env"], r["batch_size"], r["mode"]) for r in rp["sampling"]}
    assert combos == {(e, b, m) for e in ("Hopper-v5", "Ant-v5") for b in (100, 256)
                      for m in ("paced", "saturating")}
    assert all(positive(r["batches_per_s"]) and positive(r["p99_ms"]) and r["p50_ms"] <= r["p99_ms"]
               for r in rp["sampling"])
    assert "## 3. Replay server" in md
    # 4. scaling, one row per N of the quick configuration (N = 2: N = 1 is row 1's run).
    assert [r["learners"] for r in res["scaling"]] == [2]
    assert all(positive(r["env_steps_per_s"]) and positive(r["updates_per_s"]) for r in res["scaling"])
    assert "| 2 |" in md
    # 5. memory against the data's bytes.
    m = rp["memory"]
    assert m["env"] == "Ant-v5" and m["transitions"] > 0 and m["rss_bytes"] > m["rss_empty_bytes"] > 0
    assert m["data_bytes"] == m["transitions"] * (2 * 105 + 8 + 2) * 4
    assert "## 5. Replay server memory" in md
    # 6. every algorithm's update against its floor, with FLOOR.md beside the results
    assert set(res["floor"]["cases"]) == {"td3", "sac-v1", "sac-v2", "dqn"}
    assert all(positive(c["summary"]["cpu"]["ratio"]) for c in res["floor"]["cases"].values())
    assert "## 6. The update against its floor" in md and (tmp_path / "FLOOR.md").is_file()
    rows = res["cost"]["rows"]
    assert {(r["kind"], r["code"], r["group"]) for r in rows} == {(k, c, g) for c in ("after", "bare")
                                                                   for k, g in (("insert", 64), ("sample", 1))}
    assert all(positive(r["cpu_us_per_message"]) for r in rows if r["code"] == "after")
    assert "## 7. Replay server: CPU per message" in md
