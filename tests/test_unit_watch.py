"""chief.watch: render() of hand-built statuses, the callbacks' handling of bad input, and --once on loopback."""

from __future__ import annotations

import threading
import types

import msgspec
import pytest
from rich.console import Console
from rich.table import Table

import proto
from chief import watch
from chief.watch import render
from proto import ChiefStatus, LearnerRow, ReplayStatus

RUN = "watchtest"
ENDPOINT = "tcp/127.0.0.1:17466"  # only shown by render(); the loopback tests pick a free port below


def text(renderable, width: int = 160) -> str:
    console = Console(record=True, width=width, file=open("/dev/null", "w"))
    console.print(renderable)
    return console.export_text()


def chief_status(**over) -> ChiefStatus:
    rows = [
        LearnerRow(learner=0, alive=True, t=1500, env_steps=1500, last_reward=812.5, mean_reward=701.25,
                   episodes=42, updates_per_s=123.4, last_eval=999.5, phase="run"),
        LearnerRow(learner=1, alive=False, t=1200, env_steps=1200, last_reward=-3.5, mean_reward=None,
                   episodes=7, updates_per_s=0.0, last_eval=None, phase="wait"),
        LearnerRow(learner=2, alive=True, t=1490, env_steps=1490, last_reward=640.0, mean_reward=655.75,
                   episodes=40, updates_per_s=98.6, last_eval=870.25, phase="run"),
    ]
    fields = dict(period=14, t=1500, env_steps=4190, env_steps_budget=10000, beta=0.125, best=2, learners=rows,
                  d_best=0.03416, d_change=0.01234, best_eval=999.5, elapsed_s=3725.0, phase="run")
    fields.update(over)
    # Through the wire format, as the watcher gets it.
    return ChiefStatus.decode(ChiefStatus(**fields).encode())


def replay_status(**over) -> ReplayStatus:
    fields = dict(size=4190, capacity=1000000, inserts=4190, sample_requests=3100, batches_served=12400,
                  insert_rate=95.5, sample_rate=380.25, rejected={"transition": 3, "sample_request": 1},
                  obs_dim=11, act_dim=3)
    fields.update(over)
    return ReplayStatus.decode(ReplayStatus(**fields).encode())


def test_waiting_line_before_any_status():
    out = text(render(None, None, RUN, ENDPOINT))
    assert f"waiting for the chief of run {RUN} at {ENDPOINT}" in out
    assert "replay" in out and "no status yet" in out


def test_replay_status_before_the_chief():
    out = text(render(None, replay_status(), RUN, ENDPOINT))
    assert f"waiting for the chief of run {RUN} at {ENDPOINT}" in out
    assert "4190 / 1000000" in out


def test_header_shows_the_run_at_a_glance():
    out = text(render(chief_status(), replay_status(), RUN, ENDPOINT))
    for needle in (f"run {RUN}", "phase run", "period 14", "t 1500", "env steps 4190 / 10000 (41.9%)",
                   "beta 0.125", "best b 2", "D_best 0.03416", "D_change 0.01234", "best eval 999.5",
                   "elapsed 1:02:05"):
        assert needle in out, (needle, out)


def test_learner_table_rows():
    out = text(render(chief_status(), replay_status(), RUN, ENDPOINT))
    lines = out.splitlines()
    row = {i: next(ln for ln in lines if ln.strip().startswith(f"{i} ")) for i in range(3)}
    for needle in ("yes", "run", "1500", "812.5", "701.2", "42", "123.4", "999.5"):
        assert needle in row[0], (needle, row[0])
    for needle in ("no", "wait", "1200", "-3.5", "7", "0.0"):
        assert needle in row[1], (needle, row[1])
    assert row[2].strip().startswith("2 *")  # the best learner is marked ...
    assert "*" not in row[0] and "*" not in row[1]
    for needle in ("1490", "640.0", "655.8", "40", "98.6", "870.2"):
        assert needle in row[2], (needle, row[2])


def test_best_row_highlighted_and_dead_rows_dimmed():
    group = render(chief_status(), None, RUN, ENDPOINT)
    (table,) = [r for r in group.renderables if isinstance(r, Table)]
    styles = [str(r.style) for r in table.rows]
    assert "dim" in styles[1]  # learner 1: alive False
    assert "bold" in styles[2] and "dim" not in styles[2]  # learner 2: b
    assert "dim" not in styles[0] and "bold" not in styles[0]


def test_replay_line():
    out = text(render(chief_status(), replay_status(), RUN, ENDPOINT))
    for needle in ("size 4190 / 1000000 (0.4%)", "inserts 4190 (95.5/s)", "batches served 12400 (380.2/s)",
                   "sample requests 3100", "sample_request 1", "transition 3"):
        assert needle in out, (needle, out)
    assert "rejected none" in text(render(chief_status(), replay_status(rejected={}), RUN, ENDPOINT))


def test_missing_values_and_no_best_yet():
    st = chief_status(period=0, best=-1, d_best=None, d_change=None, best_eval=None, phase="start", env_steps=0)
    out = text(render(st, None, RUN, ENDPOINT))
    assert "best b -" in out and "D_best -" in out and "D_change -" in out and "best eval -" in out
    assert "phase start" in out and "(0.0%)" in out
    assert "no status yet" in out


def test_network_strings_are_not_markup():
    rows = [msgspec.structs.replace(chief_status().learners[0], phase="[bold red]x[/]")]
    out = text(render(chief_status(learners=rows), None, "r[b]1", ENDPOINT))
    assert "[bold red]x[/]" in out and "run r[b]1" in out


def test_stale_and_gone_chief():
    st = chief_status()
    assert "no chief status for 12 s" in text(render(st, None, RUN, ENDPOINT, chief_age_s=12.0))
    assert "no chief status" not in text(render(st, None, RUN, ENDPOINT, chief_age_s=1.0))
    assert "the chief is gone" in text(render(st, None, RUN, ENDPOINT, chief_alive=False))
    done = chief_status(phase="done")
    out = text(render(done, None, RUN, ENDPOINT, chief_alive=False, chief_age_s=60.0))
    assert "the chief is gone" not in out and "no chief status" not in out


def test_narrow_terminal_still_renders():
    out = text(render(chief_status(), replay_status(), RUN, ENDPOINT), width=60)
    assert "999.5" in out


# --- the callbacks: decode and store, count the malformed, never raise ---------------------------

class FakeSession:
    def declare_subscriber(self, key, cb, **kw):
        return types.SimpleNamespace(key=key, cb=cb, undeclare=lambda: None)

    def liveliness(self):
        return self


def sample(payload: bytes, key: str):
    return types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: payload), key_expr=key)


def test_callbacks_keep_the_newest_and_count_garbage():
    w = watch.Watcher(FakeSession(), RUN)
    keys = proto.Keys(RUN)
    assert [d.key for d in w.decls] == [keys.chief_status, keys.replay_status, keys.alive("chief", 0)]
    w._on_chief(sample(b"\xc1garbage", keys.chief_status))
    w._on_chief(sample(replay_status().encode(), keys.chief_status))  # the wrong kind
    w._on_replay(sample(b"", keys.replay_status))
    assert w.latest.chief is None and w.latest.replay is None and not w.got_chief.is_set()
    assert w.rejects.counts == {"chief_status": 2, "replay_status": 1}
    w._on_chief(sample(chief_status().encode(), keys.chief_status))
    w._on_replay(sample(replay_status().encode(), keys.replay_status))
    assert w.got_chief.is_set() and not w.chief_done.is_set()
    assert w.latest.chief.period == 14 and w.latest.replay.size == 4190
    w._on_chief(sample(chief_status(phase="done", period=15).encode(), keys.chief_status))
    assert w.chief_done.is_set() and w.latest.chief.period == 15
    out = text(w.screen(RUN, ENDPOINT))
    assert "period 15" in out and "chief_status 2" in out


# --- --once against a real router on loopback ----------------------------------------------------

@pytest.fixture
def router(endpoint):
    """A Zenoh router like the replay server's, on a free loopback port; yields (session, endpoint)."""
    cfg = types.SimpleNamespace(zenoh_config=None, listen=None, connect=None, endpoint=endpoint)
    session = proto.transport.open_session(cfg, hub=True)
    yield session, endpoint
    proto.transport.close_session(session)


def test_once_prints_the_table(router, capsys):
    router, endpoint = router
    keys = proto.Keys(RUN)
    pub_c = router.declare_publisher(keys.chief_status, congestion_control=proto.transport.BLOCK)
    pub_r = router.declare_publisher(keys.replay_status, congestion_control=proto.transport.BLOCK)
    stop = threading.Event()

    def publish():  # like the chief and the replay server: every status period
        while not stop.is_set():
            pub_c.put(chief_status().encode())
            pub_r.put(replay_status().encode())
            stop.wait(0.1)

    th = threading.Thread(target=publish, daemon=True)
    th.start()
    try:
        code = watch.main(["--run", RUN, "--endpoint", endpoint, "--once", "--timeout", "10"])
    finally:
        stop.set()
        th.join()
    out = capsys.readouterr().out
    assert code == 0
    assert "env steps 4190 / 10000 (41.9%)" in out and "batches served 12400" in out


def test_once_without_a_chief_exits_3(router, capsys):
    _, endpoint = router
    with pytest.raises(SystemExit) as exc:
        watch.main(["--run", RUN, "--endpoint", endpoint, "--once", "--timeout", "0.5"])
    assert exc.value.code == proto.runtime.EXIT_PEER_MISSING
    assert f"no status from the chief of run {RUN}" in capsys.readouterr().err


def test_bad_run_name_exits_2():
    with pytest.raises(SystemExit) as exc:
        watch.main(["--run", "a*b", "--once"])
    assert exc.value.code == proto.runtime.EXIT_BAD_INPUT


# --- charts, the time left, finding a run by its folder ---------------------------------------------

def test_sparkline_maps_lowest_to_highest_block():
    assert watch.sparkline([0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]) == "▁▂▃▄▅▆▇█"
    assert watch.sparkline([5.0, 5.0]) == "▁▁"  # flat: no division by a zero range
    assert watch.sparkline([1.0, float("nan"), 3.0]) == "▁ █"
    assert watch.sparkline(list(range(100)), width=10) == watch.sparkline(list(range(90, 100)))
    assert watch.sparkline([]) == ""


def test_time_left_from_the_recent_rate():
    # 1000 env steps in 10 s: the 6000 left of a 10000 budget take 60 s.
    assert watch.time_left([(0.0, 3000), (5.0, 3500), (10.0, 4000)], 10000) == pytest.approx(60.0)
    assert watch.time_left([(0.0, 3000)], 10000) is None  # one sample: no rate yet
    assert watch.time_left([(0.0, 3000), (10.0, 3000)], 10000) is None  # not moving (a barrier wait)
    assert watch.time_left([(0.0, 9000), (1.0, 12000)], 10000) == 0.0


def test_charts_of_the_curve_and_beta_and_the_time_left():
    curve = [[1000.0 * (k + 1), 100.0 * k, 50.0 * k] for k in range(8)]
    betas = [1.0, 0.5, 0.25, 0.5, 1.0, 2.0]
    out = text(render(chief_status(curve=curve, betas=betas), replay_status(), RUN, ENDPOINT, left_s=3725.0))
    assert "eval max   ▁▂▃▄▅▆▇█  last 700.0  (8 evaluations, env steps 1000..8000)" in out
    assert "eval mean  ▁▂▃▄▅▆▇█  last 350.0" in out
    # beta on a log scale: 0.25 lowest, 2 highest
    assert "beta (log) " in out and "last 2  (6 periods, 0.25..2)" in out
    assert out.split("beta (log) ")[1].startswith("▆▃▁▃▆█")
    assert "left ~1:02:05" in out
    plain = text(render(chief_status(), None, RUN, ENDPOINT))
    assert "eval max" not in plain and "left -" in plain  # no history yet, no estimate yet


def test_status_history_is_checked_on_decode():
    with pytest.raises(proto.DecodeError):
        chief_status(curve=[[1.0, 2.0]])  # a curve row is [env_steps, max, mean]


def test_a_run_is_found_by_folder_name_or_latest(tmp_path):
    from proto import RunConfig, WatchConfig

    for name, port in (("a", 7501), ("b", 7502)):
        RunConfig(run=name, run_dir=str(tmp_path), endpoint=f"tcp/127.0.0.1:{port}").write(
            tmp_path / name / "config.json")
    (tmp_path / "latest").symlink_to("b")
    by_folder = WatchConfig(target=str(tmp_path / "a"))
    assert by_folder.locate() == tmp_path / "a" and (by_folder.run, by_folder.endpoint) == ("a", "tcp/127.0.0.1:7501")
    by_name = WatchConfig(target="a", run_dir=str(tmp_path), endpoint="tcp/10.0.0.9:7447")
    by_name.locate()
    assert (by_name.run, by_name.endpoint) == ("a", "tcp/10.0.0.9:7447")  # a flag given still wins
    latest = WatchConfig(run_dir=str(tmp_path))
    latest.locate()
    assert (latest.run, latest.endpoint) == ("b", "tcp/127.0.0.1:7502")
    remote = WatchConfig(target="elsewhere", run_dir=str(tmp_path))
    assert remote.locate() is None and (remote.run, remote.endpoint) == ("elsewhere", "tcp/127.0.0.1:7447")
    with pytest.raises(ValueError, match="does not exist"):
        WatchConfig(run_dir=str(tmp_path / "none")).locate()
    with pytest.raises(ValueError, match="no run folder at"):
        WatchConfig(target=str(tmp_path / "none")).locate()
