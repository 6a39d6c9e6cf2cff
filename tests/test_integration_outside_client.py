"""A client written from proto/README.md alone (zenoh, msgpack and numpy; none of this project's code):
README's own example code, run against a real run, prints the chief's statuses and views a sample's
fields; and a payload of the previous schema version is refused and counted, not taken."""

from __future__ import annotations

import contextlib
import io
import re

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import ROOT, SMALL_RUN, Observer, finish, local_sh

pytestmark = pytest.mark.slow  # a real run: left out of the quick loop (pytest -m "not slow")


def readme_blocks() -> list[str]:
    text = (ROOT / "proto" / "README.md").read_text()
    example = text[text.index("## Example: print a run's chief status"):]
    return re.findall(r"```python\n(.*?)```", example, re.S)


def test_the_readme_client_reads_a_run_and_a_version_1_payload_is_refused(endpoint, tmp_path):
    run = "outside"
    p = local_sh(["--run", run, "--run-dir", str(tmp_path), "--endpoint", endpoint, "--learners", "2",
                  "--env-steps", "20000", *SMALL_RUN])
    obs = Observer(run, endpoint)
    try:
        obs.wait(lambda: obs.replay and obs.replay[-1].size >= 200 and obs.chief, 180, "D and the chief's status")
        first, second = readme_blocks()
        code = first.replace('RUN, ENDPOINT = "default", "tcp/127.0.0.1:7447"',
                             f'RUN, ENDPOINT = "{run}", "{endpoint}"')
        code = code.replace("time.sleep(10)", "time.sleep(3)\n    exec(SECOND, globals())")
        out = io.StringIO()
        scope: dict = {"SECOND": second}
        with contextlib.redirect_stdout(out):
            exec(compile(code, "proto/README.md", "exec"), scope)
        lines = out.getvalue().splitlines()
        assert any(re.match(r"(run|start) period \d+ t \d+ env steps \d+/20000", line) for line in lines), lines
        rows, o = scope["rows"], scope["o"]
        assert rows.shape == (2, 100, 2 * o + scope["act"] + 2) and o == 4  # InvertedPendulum-v5
        assert set(np.unique(scope["terminated"])) <= {0.0, 1.0} and scope["reward"].shape == (2, 100)
        # What a version-1 client would send is refused (and counted), not half understood.
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(conf) as session:
            req = msgpack.packb({"v": 1, "kind": "sample_request", "learner": 0, "batches": 2, "batch_size": 100})
            replies = list(session.get(f"ipe/{run}/replay/sample", payload=req, timeout=5.0))
        assert len(replies) == 1 and replies[0].err is not None
        obs.wait(lambda: obs.replay[-1].rejected.get("sample_request") == 1, 30, "the refusal counted")
    finally:
        obs.close()
    code, text = finish(p, timeout=300)
    assert code == 0, text[-3000:]
