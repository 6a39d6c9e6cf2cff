"""Opening and closing Zenoh sessions the way every process of a run needs them.

Topology (docs/machines.md ("Zenoh endpoints")): the replay server is a Zenoh router listening on the run's
endpoint (default tcp/127.0.0.1:7447); the chief, the learners and watchers are Zenoh clients that
connect to it. Multicast scouting is always off (it fails silently on loopback). `--listen`,
`--connect` and `--zenoh-config` override this.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import json5
import yaml
import zenoh

from proto.waiting import until

log = logging.getLogger("proto.transport")

BLOCK = zenoh.CongestionControl.BLOCK
LEASE_MS = 10_000


class TransportError(RuntimeError):
    """The Zenoh session could not be opened as configured (bad endpoint, port in use, ...)."""


def config_file(path: str, role: str) -> Path:
    """The Zenoh config file of `role` ('replay', 'chief', 'learner<i>', 'watch'): `path` itself, or, where
    `path` is a folder (one file per role, as deploy/secure.py writes them), its `<role>.json5`, for a
    learner its `learner.json5` when it has no `learner<i>.json5`."""
    p = Path(path)
    if not p.is_dir():
        return p
    names = [f"{role}.json5"] + (["learner.json5"] if role.startswith("learner") else [])
    for name in names:
        if (p / name).is_file():
            return p / name
    raise TransportError(f"the Zenoh config folder {p} has no {' or '.join(names)}")


def file_keys(path: Path) -> Callable[[str], bool]:
    """Whether the config file at `path` names a key ('transport/link/tx/lease'), read from its own text:
    a file that gives a key Zenoh's default value (shared memory `true`, say) still speaks for it."""
    text = path.read_text()
    tree = yaml.safe_load(text) if path.suffix in (".yaml", ".yml") else json5.loads(text)

    def names(key: str) -> bool:
        node = tree
        for part in key.split("/"):
            if not isinstance(node, dict) or part not in node:
                return False
            node = node[part]
        return True

    return names


def _no_file(key: str) -> bool:
    return False


def _set(conf: zenoh.Config, key: str, value: str, given: Callable[[str], bool]) -> None:
    """Set `key` unless the config file gave it a value of its own."""
    if not given(key):
        conf.insert_json5(key, value)


def zenoh_config(cfg: Any, hub: bool, role: str = "") -> zenoh.Config:
    """Build the Zenoh config of one process. `hub`: this process is the run's router.

    A `--zenoh-config` file (or a folder of one file per role) gives TLS, authentication, access
    control and anything else; the role's mode, the endpoints and the lease below apply unless the
    file sets them itself, and --listen/--connect always apply (docs/security.md ("Security"))."""
    role = role or ("replay" if hub else "chief")
    if getattr(cfg, "zenoh_config", None):
        path = config_file(cfg.zenoh_config, role)
        try:
            conf = zenoh.Config.from_file(str(path))
            given = file_keys(path)
        except Exception as exc:
            raise TransportError(f"cannot read Zenoh config {path}: {exc}") from None
    else:
        conf = zenoh.Config()
        given = _no_file
    listen = cfg.listen
    connect = cfg.connect
    _set(conf, "mode", json.dumps("router" if hub else "client"), given)
    _set(conf, "scouting/multicast/enabled", "false", given)
    # Zenoh hands payloads of 3 KB and more between processes of one host through a shared-memory pool
    # that the sender reclaims from a receiver that has not confirmed its chunks for a few seconds: a
    # starved or stopped process then reads another message's bytes in what it still holds (a sample
    # reply, transitions waiting in the server's inbox). Copies over loopback instead (bench/NOTES.md §19).
    _set(conf, "transport/shared_memory/enabled", "false", given)
    # Zenoh's own lease (10 s): a killed process's tokens go at once (its TCP link closes); a hung or
    # starved one's after the lease. A shorter lease turned a few seconds of CPU starvation on a
    # loaded machine into a departure (docs/design.md, "Liveliness and lapses").
    _set(conf, "transport/link/tx/lease", str(LEASE_MS), given)
    if not hub:
        # Fail fast on a bad endpoint; processes retry opening themselves (open_session).
        _set(conf, "connect/timeout_ms", "1000", given)
        _set(conf, "connect/exit_on_failure", "true", given)
    if listen is None and not given("listen/endpoints"):
        listen = [cfg.endpoint] if hub else []
    if connect is None and not given("connect/endpoints"):
        connect = [] if hub else [cfg.endpoint]
    try:
        if listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except Exception as exc:
        raise TransportError(f"bad Zenoh endpoint in {listen or connect}: {exc}") from None
    return conf


def open_session(cfg: Any, hub: bool = False, wait_s: float = 0.0, what: str = "the replay server",
                 role: str = "") -> zenoh.Session:
    """Open a session; a client retries for `wait_s` seconds while the router is not up yet."""
    failed: list[Exception] = []

    def attempt() -> zenoh.Session | None:
        conf = zenoh_config(cfg, hub, role)
        try:
            return zenoh.open(conf)
        except Exception as exc:  # zenoh.ZError for unreachable or unbindable endpoints
            if not failed and not hub:
                log.info("waiting up to %.0f s for %s at %s", wait_s, what, ", ".join(cfg.connect or [cfg.endpoint]))
            failed.append(exc)
            return None

    session = until(attempt, 0.0 if hub else wait_s)  # a router binds at once or never
    if session is None:
        where = (cfg.listen or [cfg.endpoint]) if hub else (cfg.connect or [cfg.endpoint])
        verb = "listen on" if hub else "reach " + what + " at"
        raise TransportError(f"cannot {verb} {', '.join(where)}: {failed[-1]}")
    return session


def close_session(session: zenoh.Session, limit_s: float = 5.0) -> None:
    """Close with a time limit: close() can block ~10 s on a bad link."""
    t = threading.Thread(target=session.close, daemon=True)
    t.start()
    t.join(limit_s)


def wait_alive(session: zenoh.Session, key: str, timeout: float, stop: threading.Event | None = None) -> bool:
    """Block until a liveliness token matching `key` exists, `timeout` passes or `stop` is set (within
    0.2 s: a SIGTERM is never kept waiting)."""
    seen = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            seen.set()

    sub = session.liveliness().declare_subscriber(key, on_sample, history=True)
    try:
        return until(seen.is_set, timeout, stop, pause=seen.wait) is not None
    finally:
        sub.undeclare()


class PeerWatch:
    """Whether one peer (its liveliness token `key`) is there, kept current, and a wait for it that asks
    the network again while it seems gone (after a lapse the router does not announce it again)."""

    def __init__(self, session: zenoh.Session, key: str):
        self.session = session
        self.key = key
        self._present = threading.Event()
        self.departures = 0
        """How often the peer was seen to go (its token dropped, or this session's link to it lapsed)."""
        self._sub = session.liveliness().declare_subscriber(key, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._present.set()
        else:
            self.departures += 1
            self._present.clear()

    @property
    def present(self) -> bool:
        return self._present.is_set()

    def wait(self, timeout: float, stop: threading.Event) -> bool:
        """Until the peer is there (True), `timeout` s pass or `stop` is set (False)."""
        def there() -> bool:
            if not self._present.is_set() and token_present(self.session, self.key, timeout=1.0):
                self._present.set()
            return self._present.is_set()

        return until(there, timeout, stop, pause=self._present.wait) is not None

    def undeclare(self) -> None:
        self._sub.undeclare()


def token_present(session: zenoh.Session, key: str, timeout: float = 2.0) -> bool:
    """Whether a liveliness token matching `key` exists now (asked of the network, not remembered)."""
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=timeout))


class AliveSet:
    """The ids whose liveliness token under `key` (ending in /<id>) is present, kept current.

    The subscriber's PUT and DELETE keep it current, and `refresh` asks the network again: when this
    session's own link to the router lapses (a starved process, a cut), the router reports every
    remote token gone, and after the link is back it does not announce the tokens that still exist.
    `refresh` only adds: a token that is gone was announced gone (DELETE), and a slow answer must not
    make a live one look gone.
    """

    def __init__(self, session: zenoh.Session, key: str,
                 on_change: Callable[[int, bool], None] | None = None,
                 on_arrival: Callable[[int], None] | None = None):
        """`on_change(i, up)`: after the set changed. `on_arrival(i)`: before a new id is in the set, on
        the thread that saw it, so that whoever reads the set finds what must hold for a new token
        already done (the chief: the learner's word awaited before its rows count it)."""
        self._lock = threading.Lock()
        self.ids: set[int] = set()
        self.session = session
        self.key = key
        self._on_change = on_change
        self._on_arrival = on_arrival
        self._sub = session.liveliness().declare_subscriber(key, self._on_sample, history=True)

    @staticmethod
    def _id(key: Any) -> int | None:
        try:
            return int(str(key).rsplit("/", 1)[-1])
        except ValueError:
            return None

    def _set(self, i: int, alive: bool) -> None:
        if alive and self._on_arrival is not None:
            with self._lock:
                new = i not in self.ids
            if new:
                self._on_arrival(i)
        with self._lock:
            changed = (i in self.ids) != alive
            if alive:
                self.ids.add(i)
            else:
                self.ids.discard(i)
        if changed and self._on_change is not None:
            self._on_change(i, alive)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        i = self._id(sample.key_expr)
        if i is not None:
            self._set(i, sample.kind == zenoh.SampleKind.PUT)

    def refresh(self, timeout: float = 2.0) -> set[int]:
        """Ask the network which tokens exist and add those missing here; returns the ids."""
        for r in self.session.liveliness().get(self.key, timeout=timeout):
            if r.ok is not None and (i := self._id(r.ok.key_expr)) is not None:
                self._set(i, True)
        return self.snapshot()

    def snapshot(self) -> set[int]:
        with self._lock:
            return set(self.ids)

    def undeclare(self) -> None:
        self._sub.undeclare()


class Handover:
    """A publisher in one process: each payload, decoded as `kind`, goes to `handler(i, msg)` (the
    lock-step run's learners to its chief, through the wire's codec)."""

    def __init__(self, kind: Any, handler: Callable[[int, Any], None], i: int):
        self.kind, self.handler, self.i = kind, handler, i

    def put(self, payload: bytes) -> None:
        self.handler(self.i, self.kind.decode(payload))
