"""experiments/pull.py: the two terms of eq. (6) and their gradients, on networks whose gradients are
known in closed form; the command's refusals."""

from __future__ import annotations

import json

import pytest
import torch

from experiments.pull import main, measure


class Zero(torch.nn.Module):
    def forward(self, obs):
        return torch.zeros(obs.shape[0], 2)


def _linear_actor() -> torch.nn.Linear:
    torch.manual_seed(0)
    return torch.nn.Linear(3, 2)


def test_the_terms_match_their_closed_forms():
    # pi(s) = W s + c, Q(s, a) = w . a, pi^b = 0, D = 1/2 |a|^2 (eq. 4, "sum"): dQ/da = w everywhere;
    # beta dD/da = beta a; grad_c -mean Q = -w, grad_c beta mean D = beta mean_s a, grad_W = beta mean a s^T.
    actor, w, beta = _linear_actor(), torch.tensor([3.0, -4.0]), 0.5
    obs = torch.randn(64, 3, generator=torch.Generator().manual_seed(1))
    p = measure(actor, lambda s, a: (a * w).sum(-1), Zero(), obs, beta)
    with torch.no_grad():
        a = actor(obs)
        g_q = torch.cat([(-w[:, None] * obs.mean(0)[None, :]).flatten(), -w])
        g_d = beta * torch.cat([(a[:, :, None] * obs[:, None, :]).mean(0).flatten(), a.mean(0)])
    assert p.dq_da == pytest.approx(5.0)
    assert p.dpull_da == pytest.approx(float((beta * a.norm(dim=1)).median()), rel=1e-6)
    assert p.q == pytest.approx(float((a * w).sum(-1).mean()), rel=1e-6)
    assert p.distance == pytest.approx(float(0.5 * a.pow(2).sum(-1).mean()), rel=1e-6)
    assert p.grad_q == pytest.approx(float(g_q.norm()), rel=1e-5)
    assert p.grad_pull == pytest.approx(float(g_d.norm()), rel=1e-5)
    assert p.ratio == pytest.approx(float(g_d.norm() / g_q.norm()), rel=1e-5)


def test_no_pull_at_the_reference_itself_and_the_mean_distance_divides_by_the_action_dimension():
    actor = _linear_actor()
    obs = torch.randn(16, 3)
    q = lambda s, a: a.sum(-1)  # noqa: E731
    same = measure(actor, q, actor, obs, beta=2.0)
    assert (same.distance, same.grad_pull, same.dpull_da, same.ratio) == (0.0, 0.0, 0.0, 0.0)
    summed, mean = measure(actor, q, Zero(), obs, 1.0, "sum"), measure(actor, q, Zero(), obs, 1.0, "mean")
    assert mean.distance == pytest.approx(summed.distance / 2)
    assert mean.grad_pull == pytest.approx(summed.grad_pull / 2)


def test_the_command_refuses_what_it_cannot_read(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    assert "not a run folder" in capsys.readouterr().err
    (tmp_path / "config.json").write_text(json.dumps({"algo": "td3", "method": "eso", "learners": 2}))
    assert main([str(tmp_path)]) == 2
    assert "td3/eso run" in capsys.readouterr().err
    (tmp_path / "config.json").write_text(json.dumps({"algo": "td3", "method": "ipe", "learners": 2}))
    assert main([str(tmp_path)]) == 2
    assert "no complete replay snapshot" in capsys.readouterr().err
    assert main([str(tmp_path), "--states", "0"]) == 2
