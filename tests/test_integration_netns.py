"""Learners on other hosts: three network namespaces joined by veth pairs stand for three machines.
The replay server (the router) and the chief run in one, a learner in each of the others, connected
over TCP to the router's address in its namespace. The run goes to its end through a 5 s cut of one
learner's link (shorter than the lease: nothing is lost, no period waits out the barrier timeout) and a
cut of the other's past the lease (the run goes on without it and takes it back).

Every address lives inside the namespaces this test creates (10.231.0.0/16); it needs root and iproute2."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest
from conftest import PY, ROOT, SMALL_RUN, events, finish, poll_until

pytestmark = pytest.mark.slow

LEASE_S = 10  # proto.transport.LEASE_MS


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@pytest.fixture
def hosts():
    """Namespaces r (router and chief), a and b (one learner each), with veth links r-a and r-b."""
    tag = f"ipe{os.getpid() % 100000}"
    names = {h: f"{tag}{h}" for h in "rab"}
    try:
        _ip("netns", "add", names["r"])
    except (OSError, subprocess.CalledProcessError) as exc:
        pytest.skip(f"cannot create network namespaces here (needs root and iproute2): {exc}")
    made = [names["r"]]
    try:
        for h, net in (("a", 1), ("b", 2)):
            _ip("netns", "add", names[h])
            made.append(names[h])
            r_dev, h_dev = f"{tag}r{h}", f"{tag}{h}r"
            _ip("link", "add", r_dev, "netns", names["r"], "type", "veth", "peer", "name", h_dev, "netns", names[h])
            _ip("-n", names["r"], "addr", "add", f"10.231.{net}.1/24", "dev", r_dev)
            _ip("-n", names[h], "addr", "add", f"10.231.{net}.2/24", "dev", h_dev)
            _ip("-n", names["r"], "link", "set", r_dev, "up")
            _ip("-n", names[h], "link", "set", h_dev, "up")
        for ns in made:
            _ip("-n", ns, "link", "set", "lo", "up")
        yield names, tag
    finally:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def _start(ns: str, role: str, args: list[str], out: Path) -> subprocess.Popen:
    f = open(out, "w")
    return subprocess.Popen(["ip", "netns", "exec", ns, PY, "-m", role, *args], cwd=ROOT, stdout=f,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def _periods(path: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except FileNotFoundError:
        return []


def test_learners_in_other_namespaces_through_link_cuts(tmp_path, hosts):
    names, tag = hosts
    run = "netns"
    logs = tmp_path / "logs"
    logs.mkdir()
    common = ["--run", run, "--run-dir", str(tmp_path), "--learners", "2", "--env-steps", "12000", *SMALL_RUN,
              "--barrier-timeout", "60"]
    procs = [
        _start(names["r"], "replay", [*common, "--endpoint", "tcp/127.0.0.1:7447", "--listen", "tcp/0.0.0.0:7447"],
               logs / "replay.log"),
        _start(names["r"], "chief", [*common, "--endpoint", "tcp/127.0.0.1:7447"], logs / "chief.log"),
    ]
    learners = {i: _start(names[h], "learner", [*common, "--id", str(i), "--endpoint", f"tcp/10.231.{i + 1}.1:7447"],
                          logs / f"learner{i}.log") for i, h in enumerate("ab")}
    chief = procs[1]
    periods = tmp_path / run / "periods.jsonl"
    both = lambda row: set(row["reports"]) == {"0", "1"}  # noqa: E731
    try:
        poll_until(lambda: len(_periods(periods)) >= 3, 180, "3 periods with both learners")
        assert all(both(r) for r in _periods(periods))

        # 1. Learner 0's link down for 5 s (under the lease), then up.
        cut_at = len(_periods(periods))
        _ip("-n", names["r"], "link", "set", f"{tag}ra", "down")
        time.sleep(5)  # the cut itself
        _ip("-n", names["r"], "link", "set", f"{tag}ra", "up")
        poll_until(lambda: len(_periods(periods)) >= cut_at + 5, 120, "5 periods after the short cut")
        folder = tmp_path / run
        assert not events(folder, "chief", "period_without"), (logs / "chief.log").read_text()[-3000:]
        assert not [e for e in events(folder, "chief", "learner_gone") if e["learner"] == 0]
        assert all(both(r) for r in _periods(periods)[cut_at + 2:]), "learner 0 left the periods after the short cut"

        # 2. Learner 1's link down past the lease: the run goes on without it, then takes it back.
        cut_at = len(_periods(periods))
        _ip("-n", names["r"], "link", "set", f"{tag}rb", "down")
        poll_until(lambda: any(e["learner"] == 1 for e in events(folder, "chief", "learner_gone")), 3 * LEASE_S,
              "the chief to see learner 1 go after the lease")
        poll_until(lambda: any(set(r["reports"]) == {"0"} for r in _periods(periods)[cut_at:]), 120,
              "a period closed without learner 1")
        _ip("-n", names["r"], "link", "set", f"{tag}rb", "up")
        back_from = len(_periods(periods))
        poll_until(lambda: any(both(r) for r in _periods(periods)[back_from:]), 180, "learner 1 to report again")

        code, out = finish(chief, timeout=600)
        assert code == 0, (logs / "chief.log").read_text()[-3000:]
        for i, p in learners.items():
            assert p.wait(timeout=120) == 0, (logs / f"learner{i}.log").read_text()[-3000:]
        assert procs[0].wait(timeout=120) == 0, (logs / "replay.log").read_text()[-3000:]
        rows = _periods(periods)
        assert [r["period"] for r in rows] == list(range(1, len(rows) + 1)), "a period was skipped or repeated"
    finally:
        for p in [*procs, *learners.values()]:
            if p.poll() is None:
                p.kill()
                p.wait()
