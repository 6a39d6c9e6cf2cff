"""learner/nets.py's Adam: torch.optim.Adam's arithmetic and state exactly, and no import of
torch._dynamo in a learner's updates (seconds of CPU and tens of MB at every learner's start)."""

from __future__ import annotations

import json
import subprocess

import torch
from conftest import PY, ROOT

from learner.nets import Adam, adam


def _train(make, steps: int = 40, state=None):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.ReLU(), torch.nn.Linear(32, 2))
    opt = make(net.parameters())
    if state is not None:
        net.load_state_dict(state[0])
        opt.load_state_dict(state[1])
    g = torch.Generator().manual_seed(1 if state is None else 2)
    for _ in range(steps):
        loss = net(torch.randn(16, 4, generator=g)).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return net, opt


def test_the_same_parameters_and_state_as_torch_adam():
    ours, ours_opt = _train(lambda p: adam(p, 3e-4))
    ref, ref_opt = _train(lambda p: torch.optim.Adam(p, lr=3e-4, fused=True))
    assert isinstance(ours_opt, Adam) and isinstance(ours_opt, torch.optim.Adam)
    assert all(torch.equal(a, b) for a, b in zip(ours.parameters(), ref.parameters(), strict=True))
    sd, ref_sd = ours_opt.state_dict(), ref_opt.state_dict()
    assert sd["param_groups"] == ref_sd["param_groups"]
    assert sd["state"].keys() == ref_sd["state"].keys()
    for k, s in sd["state"].items():
        assert all(torch.equal(s[name], ref_sd["state"][k][name]) for name in ("step", "exp_avg", "exp_avg_sq"))
    # A checkpoint of either goes on in the other, step for step (learner/checkpoint.py saves state_dict).
    a, _ = _train(lambda p: adam(p, 3e-4), state=(ref.state_dict(), ref_sd))
    b, _ = _train(lambda p: torch.optim.Adam(p, lr=3e-4, fused=True), state=(ours.state_dict(), sd))
    assert all(torch.equal(x, y) for x, y in zip(a.parameters(), b.parameters(), strict=True))


SCRIPT = r"""
import json, sys
import torch
from learner.algorithm import build_algorithm
from learner.envs import env_dims, make_env
from learner.nets import Batch
from proto import RunConfig

out = {}
for algo, variant, env in (("td3", "v1", "InvertedPendulum-v5"), ("sac", "v1", "InvertedPendulum-v5"),
                           ("sac", "v2", "InvertedPendulum-v5"), ("dqn", "v1", "CartPole-v1")):
    cfg = RunConfig(algo=algo, sac_variant=variant, env=env, hidden=(16, 16))
    dims = env_dims(make_env(env, algo))
    a = build_algorithm(cfg, dims, torch.device("cpu"), 1)
    B = 8
    obs = torch.randn(B, dims.obs_dim)
    act = torch.randint(0, 2, (B, 1)).float() if algo == "dqn" else torch.rand(B, dims.act_dim) * 2 - 1
    batch = Batch(obs, act, torch.randn(B), torch.randn(B, dims.obs_dim), torch.zeros(B))
    for _ in range(4):
        a.update(batch, 1.0, True)
    out[f"{algo}-{variant}"] = a.updates
out["dynamo"] = "torch._dynamo" in sys.modules
print(json.dumps(out))
"""


def test_no_algorithm_imports_torch_dynamo():
    p = subprocess.run([PY, "-c", SCRIPT], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.splitlines()[-1])
    assert out == {"td3-v1": 4, "sac-v1": 4, "sac-v2": 4, "dqn-v1": 4, "dynamo": False}
