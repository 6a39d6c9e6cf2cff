"""ipe-watch [RUN] (python -m chief.watch): a live view of a run, from the chief's and the replay server's status.

RUN is a run folder or a run's name under --run-dir (its config.json says the endpoint), by default
runs/latest; a run on another machine is `--run NAME --endpoint tcp/HOST:PORT`. A Zenoh client of the
run's router (the replay server) that only listens: it subscribes to ``chief/status`` and
``replay/status`` (proto/README.md), keeps the newest of each, and redraws a `rich` table twice a
second, with sparkline charts of the evaluation curve and of beta (the status carries their last 60
points) and an estimate of the time left. It ends by itself when the chief's status says 'done'
(exit 0), on Ctrl-C (exit 130), or, with --once, after printing one table (exit 0; 3 if no status came).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import zenoh
from rich import box
from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.logging import RichHandler
from rich.table import Table
from rich.text import Text

from proto import ChiefStatus, Keys, RejectCounter, ReplayStatus, RunConfig, WatchConfig
from proto.runtime import (
    EXIT_BAD_INPUT,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_PEER_MISSING,
    EXIT_TRANSPORT,
    fail,
    parse,
    stop_event,
)
from proto.transport import TransportError, close_session, open_session
from proto.waiting import until

log = logging.getLogger("watch")

STALE_S = 5.0  # a chief status older than this is shown as stale (the chief publishes every 0.5 s)
REPLAY_DONE_WAIT_S = 3.0  # after the chief's 'done': how long to wait for the replay server's final counters

PHASE_STYLE = {"start": "yellow", "wait": "yellow", "run": "green", "done": "cyan"}
RATE_WINDOW_S = 120.0  # the time-left estimate uses the environment steps of the last two minutes
SPARKS = "▁▂▃▄▅▆▇█"


# --- rendering (pure: no Zenoh, no clock) ---------------------------------------------------------

def _fmt(x: object, spec: str = ".1f") -> str:
    """A number as `spec`, None as '-'. Values come from the network: anything else is shown as is."""
    if x is None:
        return "-"
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return str(x)[:24]
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    try:
        return format(x, spec)
    except (TypeError, ValueError):
        return str(x)


def _duration(seconds: object) -> str:
    if not isinstance(seconds, (int, float)) or isinstance(seconds, bool) or not math.isfinite(seconds) \
            or seconds < 0:
        return _fmt(seconds)
    s = int(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _field(label: str, value: str, style: str = "bold") -> Text:
    # Text, never markup: run names and phases come from the network and may hold '[...]'.
    return Text.assemble((label + " ", "dim"), (value, style))


def _line(*parts: Text) -> Text:
    return Text("  ").join(parts)


def sparkline(values: Sequence[float], width: int = 40) -> str:
    """The last `width` values as block characters, lowest to highest (non-finite ones as spaces)."""
    vals = [v for v in values[-width:] if isinstance(v, (int, float)) and not isinstance(v, bool)]
    finite = [v for v in vals if math.isfinite(v)]
    if not finite:
        return ""
    lo, hi = min(finite), max(finite)
    top = len(SPARKS) - 1
    return "".join(" " if not math.isfinite(v) else SPARKS[0 if hi == lo else round((v - lo) / (hi - lo) * top)]
                   for v in vals)


def time_left(samples: Sequence[tuple[float, int]], budget: int) -> float | None:
    """Seconds until `budget` environment steps, at the rate of `samples` ((time, env steps), oldest first);
    None until the steps have moved."""
    if len(samples) < 2 or budget <= 0:
        return None
    (t0, s0), (t1, s1) = samples[0], samples[-1]
    if t1 <= t0 or s1 <= s0:
        return None
    return max(budget - s1, 0) / ((s1 - s0) / (t1 - t0))


def _charts(st: ChiefStatus) -> Text | None:
    """The evaluation curve (max and mean over learners) and beta over the last periods, as sparklines."""
    lines = []
    curve = [r for r in st.curve if isinstance(r, list) and len(r) == 3]
    if curve:
        span = f"  ({len(curve)} evaluations, env steps {_fmt(curve[0][0], '.0f')}..{_fmt(curve[-1][0], '.0f')})"
        lines.append(Text.assemble(("eval max   ", "dim"), (sparkline([r[1] for r in curve]), "green"),
                                   ("  last ", "dim"), (_fmt(curve[-1][1]), "bold"), (span, "dim")))
        lines.append(Text.assemble(("eval mean  ", "dim"), (sparkline([r[2] for r in curve]), "cyan"),
                                   ("  last ", "dim"), (_fmt(curve[-1][2]), "bold")))
    betas = [b for b in st.betas if isinstance(b, (int, float)) and b > 0]
    if betas:
        # log10: beta moves by factors of 2 between 1e-3 and 1e3 (eq. 2)
        lines.append(Text.assemble(("beta (log) ", "dim"), (sparkline([math.log10(b) for b in betas]), "magenta"),
                                   ("  last ", "dim"), (_fmt(betas[-1], ".4g"), "bold"),
                                   (f"  ({len(betas)} periods, {_fmt(min(betas), '.3g')}..{_fmt(max(betas), '.3g')})",
                                    "dim")))
    return Text("\n").join(lines) if lines else None


def _header(st: ChiefStatus, run: str, left_s: float | None = None) -> Text:
    budget = st.env_steps_budget
    pct = f" ({100.0 * st.env_steps / budget:.1f}%)" if budget > 0 else ""
    progress = _line(
        _field("run", run),
        _field("phase", st.phase, "bold " + PHASE_STYLE.get(st.phase, "")),
        _field("period", _fmt(st.period, "d")),
        _field("t", _fmt(st.t, "d")),
        _field("env steps", f"{_fmt(st.env_steps, 'd')} / {_fmt(budget, 'd')}{pct}"),
        _field("elapsed", _duration(st.elapsed_s)),
        _field("left", "-" if left_s is None or st.phase == "done" else "~" + _duration(left_s)),
    )
    guide = _line(
        _field("beta", _fmt(st.beta, ".4g")),
        _field("best b", "-" if st.best < 0 else str(st.best)),
        _field("D_best", _fmt(st.d_best, ".4g")),
        _field("D_change", _fmt(st.d_change, ".4g")),
        _field("best eval", _fmt(st.best_eval)),
        _field("chief rejected", _rejected(st.rejected), "bold" if not st.rejected else "bold red"),
    )
    return Text("\n").join([progress, guide])


def _learner_table(st: ChiefStatus) -> RenderableType:
    try:
        rows = sorted(st.learners, key=lambda r: r.learner if isinstance(r.learner, int) else -1)
    except Exception as exc:  # a hand-built status with a bad row; decode() already refuses these
        return Text(f"learner rows unreadable: {exc}", style="red")
    table = Table(box=box.SIMPLE_HEAD, caption="* best learner b   dim: liveliness token gone",
                  caption_justify="left", header_style="bold")
    for name in ("id", "alive", "phase", "t", "env steps", "last R", "mean R (E_r)", "episodes",
                 "upd/s", "last eval"):
        table.add_column(name, justify="left" if name in ("id", "alive", "phase") else "right")
    for r in rows:
        best = r.learner == st.best
        alive = r.alive is True
        style = "dim" if not alive else ("bold green" if best else "")
        table.add_row(
            Text(f"{r.learner}{' *' if best else ''}"),
            Text("yes" if alive else "no", style="" if alive else "red"),
            Text(str(r.phase), style=PHASE_STYLE.get(str(r.phase), "")),
            Text(_fmt(r.t, "d")),
            Text(_fmt(r.env_steps, "d")),
            Text(_fmt(r.last_reward)),
            Text(_fmt(r.mean_reward)),
            Text(_fmt(r.episodes, "d")),
            Text(_fmt(r.updates_per_s)),
            Text(_fmt(r.last_eval)),
            style=style,
        )
    return table


def _rejected(counts: object) -> str:
    if not isinstance(counts, dict) or not counts:
        return "none"
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items(), key=lambda kv: str(kv[0])))


def _replay_line(rp: ReplayStatus | None) -> Text:
    if rp is None:
        return _line(Text("replay", style="bold"), Text("no status yet", style="yellow"))
    fill = f" ({100.0 * rp.size / rp.capacity:.1f}%)" if rp.capacity > 0 else ""
    parts = [
        Text("replay", style="bold"),
        _field("size", f"{_fmt(rp.size, 'd')} / {_fmt(rp.capacity, 'd')}{fill}"),
        _field("inserts", f"{_fmt(rp.inserts, 'd')} ({_fmt(rp.insert_rate)}/s)"),
        _field("batches served", f"{_fmt(rp.batches_served, 'd')} ({_fmt(rp.sample_rate)}/s)"),
        _field("sample requests", _fmt(rp.sample_requests, "d")),
        _field("rejected", _rejected(rp.rejected), "bold" if not rp.rejected else "bold red"),
    ]
    if rp.obs_dim or rp.act_dim:
        parts.append(_field("obs/act dim", f"{rp.obs_dim}/{rp.act_dim}"))
    if rp.phase != "run":
        parts.append(_field("phase", rp.phase, "bold " + PHASE_STYLE.get(rp.phase, "")))
    return _line(*parts)


def render(chief: ChiefStatus | None, replay: ReplayStatus | None, run: str, endpoint: str, *,
           chief_age_s: float | None = None, chief_alive: bool | None = None,
           dropped: dict[str, int] | None = None, left_s: float | None = None) -> RenderableType:
    """The watcher's screen for the newest statuses (None: none received yet).

    `chief_age_s`: seconds since that chief status arrived; `chief_alive`: whether the chief's
    liveliness token is present (None: unknown); `dropped`: malformed statuses this watcher dropped;
    `left_s`: the estimated seconds to the end of the budget (time_left).
    """
    parts: list[RenderableType] = []
    if chief is None:
        parts.append(Text(f"waiting for the chief of run {run} at {endpoint}", style="yellow"))
    else:
        parts.append(_header(chief, run, left_s))
        charts = _charts(chief)
        if charts is not None:
            parts.append(charts)
        if chief.phase != "done":
            if chief_alive is False:
                parts.append(Text("the chief is gone (its liveliness token dropped) without finishing the run",
                                  style="bold red"))
            elif chief_age_s is not None and chief_age_s > STALE_S:
                parts.append(Text(f"no chief status for {chief_age_s:.0f} s", style="bold yellow"))
        parts.append(_learner_table(chief))
    parts.append(_replay_line(replay))
    if dropped:
        parts.append(Text(f"this watcher dropped malformed statuses: {_rejected(dropped)}", style="red"))
    return Group(*parts)


# --- the Zenoh side -------------------------------------------------------------------------------

@dataclass
class _Latest:
    chief: ChiefStatus | None = None
    chief_at: float = 0.0
    replay: ReplayStatus | None = None
    chief_alive: bool | None = None
    steps: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=4096))
    """(monotonic time, env steps) of the chief statuses of the last RATE_WINDOW_S seconds."""


class Watcher:
    """Subscribes to the statuses of one run and keeps the newest of each (callbacks only decode and store)."""

    def __init__(self, session: zenoh.Session, run: str):
        self.keys = Keys(run)
        self.rejects = RejectCounter(log)
        self.latest = _Latest()
        self.got_chief = threading.Event()
        self.chief_done = threading.Event()
        self.replay_done = threading.Event()
        self._render_failed = False
        self.decls = [
            session.declare_subscriber(self.keys.chief_status, self._on_chief),
            session.declare_subscriber(self.keys.replay_status, self._on_replay),
            session.liveliness().declare_subscriber(self.keys.alive("chief", 0), self._on_chief_alive,
                                                    history=True),
        ]

    def _on_chief(self, sample: zenoh.Sample) -> None:
        st = self.rejects.decode(ChiefStatus, sample.payload.to_bytes(), str(sample.key_expr))
        if st is None:
            return
        now = time.monotonic()
        self.latest.chief, self.latest.chief_at = st, now
        steps = self.latest.steps
        if isinstance(st.env_steps, int):
            steps.append((now, st.env_steps))
        while steps and steps[0][0] < now - RATE_WINDOW_S:
            steps.popleft()
        self.got_chief.set()
        if st.phase == "done":
            self.chief_done.set()

    def _on_replay(self, sample: zenoh.Sample) -> None:
        st = self.rejects.decode(ReplayStatus, sample.payload.to_bytes(), str(sample.key_expr))
        if st is None:
            return
        self.latest.replay = st
        if st.phase == "done":
            self.replay_done.set()

    def _on_chief_alive(self, sample: zenoh.Sample) -> None:
        self.latest.chief_alive = sample.kind == zenoh.SampleKind.PUT

    def screen(self, run: str, endpoint: str) -> RenderableType:
        s = self.latest
        age = time.monotonic() - s.chief_at if s.chief is not None else None
        try:
            left = time_left(list(s.steps), s.chief.env_steps_budget) if s.chief is not None else None
            return render(s.chief, s.replay, run, endpoint, chief_age_s=age, chief_alive=s.chief_alive,
                          dropped=dict(self.rejects.counts), left_s=left)
        except Exception as exc:  # a status that decodes but cannot be shown must not end the watcher
            if not self._render_failed:
                log.exception("cannot render the status (shown once)")
                self._render_failed = True
            return Text(f"cannot render the status of run {run}: {exc}", style="red")

    def undeclare(self) -> None:
        for d in self.decls:
            d.undeclare()


def _runs_with_a_chief(session: zenoh.Session) -> list[str]:
    """Names of the runs whose chief has a liveliness token on this network (for the 'no status' hint)."""
    key = Keys("*").alive_all("chief")
    at = len(Keys("x").prefix.split("/")) - 1  # the chunk that holds the run name
    runs = set()
    try:
        for reply in session.liveliness().get(key, timeout=1.0):
            if reply.ok is not None:
                runs.add(str(reply.ok.key_expr).split("/")[at])
    except Exception:  # only a hint
        pass
    return sorted(runs)


def _wait(cond: Callable[[], bool], stop: threading.Event, timeout: float) -> bool:
    """Wait until cond() holds (True), or until Ctrl-C or `timeout` (False): cond() reads state that
    Zenoh callbacks set."""
    return until(cond, timeout, stop, every=0.1, pause=stop.wait) is not None


def main(args: list[str] | None = None) -> int:
    cfg = parse(WatchConfig, "Live view of an IPE run: the chief's and the replay server's status.", args,
                prog="ipe-watch")
    try:
        cfg.locate()  # the run's name and endpoint, from its folder where there is one
        run = str(cfg.run)
        RunConfig(run=run).validate()  # the same run-name rules as every process of the run
    except ValueError as exc:
        fail(str(exc), EXIT_BAD_INPUT)
    if not cfg.timeout > 0:
        fail(f"--timeout must be > 0, got {cfg.timeout}", EXIT_BAD_INPUT)
    # Log through rich on stderr, so that a warning (a dropped status) prints above the live table.
    logging.basicConfig(level=logging.INFO, format="%(message)s",
                        handlers=[RichHandler(console=Console(stderr=True), show_path=False)])
    where = ", ".join(cfg.connect or [str(cfg.endpoint)])
    deadline = time.monotonic() + cfg.timeout
    try:
        session = open_session(cfg, hub=False, wait_s=cfg.timeout, what=f"the router of run {run}",
                               role="watch")
    except TransportError as exc:
        fail(f"{exc} (is run {run} up, and is --endpoint right?)", EXIT_TRANSPORT)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    stop = stop_event()
    watcher = None
    console = Console()
    if not console.is_terminal and "COLUMNS" not in os.environ:
        console = Console(width=160)  # a pipe or a log file: one line per row rather than rich's 80 columns
    try:
        watcher = Watcher(session, run)
        if cfg.once:
            # The first chief status (at least 2 s: statuses come every 0.5 s, the session may have
            # opened late), then a moment more for the replay server's.
            if not _wait(watcher.got_chief.is_set, stop, max(deadline - time.monotonic(), 2.0)):
                if stop.is_set():
                    return EXIT_INTERRUPTED
                others = [r for r in _runs_with_a_chief(session) if r != run]
                hint = f"; runs with a chief there: {', '.join(others)}" if others else ""
                fail(f"no status from the chief of run {run} at {where} within {cfg.timeout:g} s "
                     f"(is the chief up, and is --run right?){hint}", EXIT_PEER_MISSING)
            _wait(lambda: watcher.latest.replay is not None, stop, 1.0)
            console.print(watcher.screen(run, where))
            return EXIT_OK
        with Live(console=console, get_renderable=lambda: watcher.screen(run, where),
                  refresh_per_second=2, transient=False):
            if _wait(watcher.chief_done.is_set, stop, math.inf):
                # The final table with the replay server's final counters, when they come soon.
                _wait(watcher.replay_done.is_set, stop, REPLAY_DONE_WAIT_S)
        return EXIT_OK if watcher.chief_done.is_set() else EXIT_INTERRUPTED
    finally:
        if watcher is not None:
            watcher.undeclare()
        close_session(session)
        for sig, handler in handlers.items():  # main() may be called from a test: leave Ctrl-C as it was
            signal.signal(sig, handler)


if __name__ == "__main__":
    raise SystemExit(main())
