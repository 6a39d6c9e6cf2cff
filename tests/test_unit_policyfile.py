"""proto.policyfile: a policy written and read back acts exactly as the one written, for every --algo."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learner.algorithm import build_acting
from proto import RunConfig, policyfile
from proto.envspec import EnvDims


@pytest.mark.parametrize("algo,dims", [("td3", EnvDims(11, 3, 0)), ("sac", EnvDims(11, 3, 0)),
                                       ("dqn", EnvDims(4, 1, 2))])
def test_written_and_read_back_the_same_actions_on_the_same_states(tmp_path, algo, dims):
    torch.manual_seed(0)
    cfg = RunConfig(algo=algo, env="CartPole-v1" if algo == "dqn" else "Hopper-v5", hidden=(32, 16))
    acting = build_acting(cfg, dims)
    policy = acting.make_policy()
    params = {k: v.detach().numpy() for k, v in policy.state_dict().items()}
    policyfile.write(tmp_path / "p", params, {"env": cfg.env, "config": cfg.run_fields()})
    loaded, meta = policyfile.read(tmp_path / "p.json")
    assert meta["format"] == policyfile.FORMAT and meta["config"]["hidden"] == [32, 16]
    again = build_acting(RunConfig(**meta["config"]), dims).make_policy()
    again.load_state_dict({k: torch.from_numpy(v) for k, v in loaded.items()})
    states = np.random.default_rng(1).standard_normal((50, dims.obs_dim)).astype(np.float32)
    for s in states:
        np.testing.assert_array_equal(acting.greedy(policy, s), acting.greedy(again, s))


def test_resolve_names_what_it_looked_for(tmp_path):
    with pytest.raises(FileNotFoundError, match="no saved policy at"):
        policyfile.resolve(tmp_path / "nothing", run_dir=tmp_path)
