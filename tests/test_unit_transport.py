"""proto.transport.zenoh_config: a --zenoh-config file or folder adds to the role's settings;
RunConfig's run identity (what a joining learner must share with its chief); and AliveSet's order of
announcing a new token."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
import zenoh

from proto import RunConfig
from proto.transport import AliveSet, TransportError, config_file, zenoh_config
from proto.waiting import until


def _cfg(path=None, listen=None, connect=None):
    return SimpleNamespace(zenoh_config=str(path) if path else None, listen=listen, connect=connect,
                           endpoint="tcp/127.0.0.1:7999")


def test_without_a_file_the_role_sets_mode_endpoints_and_lease():
    router, client = zenoh_config(_cfg(), hub=True), zenoh_config(_cfg(), hub=False)
    assert json.loads(router.get_json("mode")) == "router" and json.loads(client.get_json("mode")) == "client"
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(client.get_json("transport/link/tx/lease")) == 10000
    assert json.loads(client.get_json("scouting/multicast/enabled")) is False
    for conf in (router, client):  # tests/test_integration_held_payloads.py: what shared memory did
        assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False


def test_a_file_adds_to_the_role_and_wins_where_it_speaks(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{transport: {link: {tx: {lease: 3000}}}, connect: {endpoints: ["tcp/127.0.0.1:7001"]}}')
    router, client = zenoh_config(_cfg(f), hub=True), zenoh_config(_cfg(f), hub=False)
    assert json.loads(router.get_json("mode")) == "router"  # one file, and still the router
    assert json.loads(client.get_json("mode")) == "client"
    assert json.loads(client.get_json("transport/link/tx/lease")) == 3000  # the file's
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7001"]
    flagged = zenoh_config(_cfg(f, connect=["tcp/127.0.0.1:7002"]), hub=False)
    assert json.loads(flagged.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7002"]  # --connect wins
    f.write_text('{mode: "peer"}')
    assert json.loads(zenoh_config(_cfg(f), hub=False).get_json("mode")) == "peer"


def test_a_file_that_gives_zenohs_default_value_still_wins(tmp_path):
    # Shared memory is on by Zenoh's default and off by the role's: the file's `true` is the file's word.
    f = tmp_path / "z.json5"
    f.write_text('{transport: {shared_memory: {enabled: true}}, // a comment, as JSON5 allows\n'
                 ' listen: {endpoints: []},}')
    router = zenoh_config(_cfg(f), hub=True)
    assert json.loads(router.get_json("transport/shared_memory/enabled")) is True
    assert json.loads(router.get_json("listen/endpoints")) == []
    assert json.loads(router.get_json("mode")) == "router"  # what it does not name is still the role's
    y = tmp_path / "z.yaml"
    y.write_text("transport:\n  shared_memory:\n    enabled: true\n")
    client = zenoh_config(_cfg(y), hub=False)
    assert json.loads(client.get_json("transport/shared_memory/enabled")) is True
    assert json.loads(client.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]


def test_an_unreadable_file_is_one_clear_error(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text("{transport: ")
    with pytest.raises(TransportError, match="cannot read Zenoh config"):
        zenoh_config(_cfg(f), hub=False)


def test_a_folder_holds_one_file_per_role(tmp_path):
    (tmp_path / "chief.json5").write_text("{}")
    (tmp_path / "learner.json5").write_text("{}")
    (tmp_path / "learner2.json5").write_text("{}")
    assert config_file(str(tmp_path), "chief") == tmp_path / "chief.json5"
    assert config_file(str(tmp_path), "learner2") == tmp_path / "learner2.json5"
    assert config_file(str(tmp_path), "learner0") == tmp_path / "learner.json5"
    with pytest.raises(TransportError, match="has no replay.json5"):
        config_file(str(tmp_path), "replay")


def test_run_identity_names_each_differing_flag_and_ignores_a_processs_own():
    run = RunConfig(env="Hopper-v5")
    assert RunConfig(env="Hopper-v5", device="cpu", torch_threads=3, endpoint="tcp/1.2.3.4:1").digest() == run.digest()
    other = RunConfig(env="Hopper-v5", period=500, hidden=(64, 64))
    assert other.digest() != run.digest()
    assert other.differences(run.run_fields()) == ["--hidden 64 64 (the run: 400 300)",
                                                   "--period 500 (the run: 250)"]


def test_a_new_token_is_announced_before_the_set_holds_it(endpoint):
    """AliveSet.on_arrival runs before the id is in the set: the chief marks a learner's word awaited
    there, so its curve never sees the learner live with a dead process's word as its newest."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        seen: list[tuple[int, bool]] = []
        alive = AliveSet(session, "t/alive/*", on_arrival=lambda i: seen.append((i, i in alive.snapshot())))
        token = session.liveliness().declare_token("t/alive/3")
        try:
            assert until(lambda: 3 in alive.snapshot(), 10.0, None, every=0.01)
            assert seen == [(3, False)]
            alive.refresh()  # asked again: not new, not announced again
            assert seen == [(3, False)]
        finally:
            token.undeclare()
            alive.undeclare()
