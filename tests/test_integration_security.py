"""The secure setup of deploy/secure.py (TLS, a user and password per process, the router's access
control), certificates made in the test: a whole run goes to its end with it; a client without
credentials cannot join; a learner's credentials can publish on its own keys but not a guide, a
control message or another learner's keys."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import ROOT, SMALL_RUN, Observer, child_pid, finish, free_port, learner_pid, local_sh

from proto import Budget, Control, Guide, Keys
from proto.transport import BLOCK, TransportError, close_session, open_session

pytestmark = pytest.mark.slow


@pytest.fixture
def kit(tmp_path):
    out = tmp_path / "zenoh"
    r = subprocess.run([sys.executable, str(ROOT / "deploy" / "secure.py"), str(out), "--learners", "2",
                        "--host", "127.0.0.1"], capture_output=True, text=True)
    if r.returncode != 0 and "needs the openssl command" in r.stderr:
        pytest.skip("no openssl command on this machine")
    assert r.returncode == 0, r.stderr
    return out


def _client(endpoint: str, zenoh_config, role: str, wait_s: float = 60.0):
    """A session as `role`. Each try has the 1 s connect timeout of the project's sessions, and a TLS
    handshake with a router on a busy machine can take longer: one that must get in tries for a minute."""
    return open_session(SimpleNamespace(zenoh_config=zenoh_config, listen=None, connect=None, endpoint=endpoint),
                        wait_s=wait_s, role=role)


def test_a_secure_run_refuses_strangers_and_forgeries(tmp_path, kit, procs):
    run = "secure"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    keys = Keys(run)
    # The run is held while the test connects (three clients, each up to seconds on a busy machine) and
    # puts: learner 0's env process frozen, so the run cannot spend its budget however fast the machine,
    # and the chief is still there to count what got through.
    budget = 6000
    p = local_sh(["--learners", "2", "--env-steps", str(budget), "--run", run, "--endpoint", endpoint,
                  "--run-dir", str(tmp_path), "--zenoh-config", str(kit), "--restarts", "0", *SMALL_RUN,
                  "--env-process", "on"])
    procs.append(p)
    obs = Observer(run, endpoint, zenoh_config=str(kit))  # the watcher's credentials: it may listen
    held = None
    try:
        obs.wait(lambda: max(obs.guides, default=-1) >= 1 and len(obs.chief) > 0, 120, "guide 1 and the chief")
        held = child_pid(learner_pid(run, endpoint, 0), "ipe-env")
        os.kill(held, signal.SIGSTOP)
        # Without credentials, with TLS or without, nobody gets in.
        for conf in (None, kit / "ca-only.json5"):
            if conf is not None:
                conf.write_text('{transport: {link: {tls: {root_ca_certificate: "%s"}}}}' % (kit / "ca.pem"))
            with pytest.raises(TransportError):
                _client(endpoint.replace("tls/", "tcp/") if conf is None else endpoint, conf, "watch", wait_s=3)
        # Learner 0's credentials: a guide with a zero phi^b, a budget that would end the run at t = 1, an
        # exit, and garbage on learner 1's keys are dropped by the router; garbage on its own key reaches
        # the chief (counted there).
        me = _client(endpoint, str(kit), "learner0")
        try:
            g = obs.guides[max(obs.guides)]
            me.put(keys.guide, Guide(period=g.period + 1, t=(g.period + 1) * 50, best=0, beta=1.0,
                                     params={k: np.zeros_like(v) for k, v in g.params.items()}, budget_seq=1).encode(),
                   congestion_control=BLOCK)
            me.put(keys.budget, Budget(t_stop=1, seq=10**6).encode(), congestion_control=BLOCK)
            me.put(keys.control, Control(command="exit", reason="forged").encode(), congestion_control=BLOCK)
            me.put(keys.episode(1), b"forged", congestion_control=BLOCK)
            me.put(keys.transitions(1), b"forged", congestion_control=BLOCK)
            me.put(keys.episode(0), b"from learner 0's own identity", congestion_control=BLOCK)
            obs.wait(lambda: obs.chief[-1].rejected.get("episode", 0) >= 1, 60, "the chief to count the own-key put")
        finally:
            close_session(me)
        os.kill(held, signal.SIGCONT)
        code, out = finish(p, timeout=400)
        assert code == 0, out[-3000:]
        assert obs.chief[-1].env_steps >= budget and obs.chief[-1].rejected == {"episode": 1}, obs.chief[-1]
        assert all(b.t_stop > 1 for b in obs.budgets), "a forged budget got through"
        assert all(any(v.any() for v in gg.params.values()) for gg in obs.guides.values()), "a forged guide got through"
        assert obs.replay[-1].rejected == {}, obs.replay[-1].rejected
        assert all(st[-1].rejected == {} for st in obs.learners.values())
    finally:
        if held is not None and p.poll() is None:
            os.kill(held, signal.SIGCONT)  # a failed wait above: the run's processes can then stop
        obs.close()
