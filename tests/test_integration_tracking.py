"""--wandb: a real run sends W&B (in its offline mode, no network) what it writes to TensorBoard, the
resolved config and the saved policies; read back from the offline run's own record file."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import pytest
from conftest import SMALL_RUN, finish, local_sh

pytestmark = pytest.mark.slow


def wandb_records(run_dir: Path) -> list:
    """Every record of the offline W&B run under `run_dir` (its .wandb file: LevelDB's log format of
    32 KiB blocks, each chunk a 7-byte head of crc, length and type, after W&B's 7-byte file head)."""
    from wandb.proto import wandb_internal_pb2 as pb

    [path] = run_dir.glob("wandb/offline-run-*/run-*.wandb")
    data, pos, block = path.read_bytes(), 7, 32768
    assert data[:4] == b":W&B"
    raw, part = [], b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # the block's tail is padding
            pos += block - pos % block
            continue
        _, n, kind = struct.unpack_from("<IHB", data, pos)
        chunk, pos = data[pos + 7:pos + 7 + n], pos + 7 + n
        if kind == 1:  # a whole record
            raw.append(chunk)
        elif kind in (2, 3):  # its first or a middle part
            part += chunk
        elif kind == 4:  # its last part
            raw.append(part + chunk)
            part = b""
    records = []
    for r in raw:
        rec = pb.Record()
        rec.ParseFromString(r)
        records.append(rec)
    return records


def test_a_run_tracked_with_wandb_offline_holds_its_config_curve_periods_and_policies(tmp_path, endpoint):
    run = "wb"
    args = ["--learners", "2", "--env-steps", "2000", "--run", run, "--run-dir", str(tmp_path), "--endpoint", endpoint,
            *SMALL_RUN, "--wandb", "ipe-test", "--wandb-group", "tests"]
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true", "WANDB_DIR": str(tmp_path)}
    code, out = finish(local_sh(args, env=env), timeout=600)
    assert code == 0, out[-3000:]
    records = wandb_records(tmp_path / run)
    [meta] = [r.run for r in records if r.WhichOneof("record_type") == "run"]
    config = {i.key: json.loads(i.value_json) for i in meta.config.update}
    assert meta.display_name == run and meta.run_group == "tests" and meta.project == "ipe-test"
    assert config["env"] == "InvertedPendulum-v5" and config["learners"] == 2 and config["period"] == 50
    # A key is stored whole or split at its slashes (nested_key).
    history = [{(i.key or "/".join(i.nested_key)): json.loads(i.value_json) for i in r.history.item}
               for r in records if r.WhichOneof("record_type") == "history"]
    curve = [(h["env_steps"], h["eval/max_return"]) for h in history if "eval/max_return" in h]
    rows = [line.split(",") for line in (tmp_path / run / "curve.csv").read_text().splitlines()[1:]]
    assert curve == [(int(r[1]), float(r[2])) for r in rows]  # every curve row, at its env steps
    betas = [h["guide/beta"] for h in history if "guide/beta" in h]
    periods = [json.loads(line) for line in (tmp_path / run / "periods.jsonl").read_text().splitlines()]
    assert betas == [p["beta"] for p in periods if p.get("beta") is not None] and betas
    [art] = [r.artifact for r in records if r.WhichOneof("record_type") == "artifact"]
    assert art.type == "model" and art.name == f"{run}-policies"
    files = {e.path for e in art.manifest.contents}
    assert {"best.json", "best.safetensors", "learner0.safetensors", "learner1.safetensors"} <= files, files
