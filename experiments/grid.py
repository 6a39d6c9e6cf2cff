"""A grid of runs from a TOML file: envs x seeds x named variants, each variant a set of run flags.

    name = "hopper-100k"          # results/<name>/ holds the runs, the plots and the table
    envs = ["Hopper-v5"]
    seeds = [0, 1, 2]
    env_steps = 100_000
    flags = {}                    # flags every run gets (optional)
    count_degraded = false        # a run that ended with fewer learners than it asked is not complete

    [variants.ipe]                # one table per variant: its flags, as deploy/local.sh takes them
    method = "ipe"
    [variants.single-x4]
    method = "single"
    updates-per-step = 4
    label = "TD3, 4 updates per env step"   # optional: the name in plots and tables
    seeds = [0, 1]                # optional: this variant on these of the grid's seeds only

A flag's value becomes `--key value`; a list `--key v1 v2`; true `--key`, false `--no-key`.
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from chief.methods import METHODS
from proto.config import RunConfig, preset_values
from proto.runinfo import RUN_MARKER

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
# Flags the runner sets itself for every run.
_RESERVED = {"run", "run-dir", "endpoint", "env", "seed", "env-steps", "id"}


class GridError(ValueError):
    """A grid file that cannot be run; the message names the key."""


@dataclass(frozen=True)
class Variant:
    name: str
    flags: dict[str, Any]
    label: str
    seeds: tuple[int, ...] | None = None  # the grid's seeds this variant runs on (None: all)

    @property
    def method(self) -> str:
        return str(self.flags.get("method", RunConfig.method))

    @property
    def learners(self) -> int:
        if "learners" in self.flags:
            return int(self.flags["learners"])
        algo = str(self.flags.get("algo", RunConfig.algo))
        return int(preset_values(algo, self.method, None).get("learners", RunConfig.learners))

    def _learning(self) -> int:
        """How many of its learners update a policy of their own (the method says: chief/methods/)."""
        return len(METHODS[self.method]().learning(self.learners)) if self.method in METHODS else self.learners

    @property
    def updates_per_env_step(self) -> float:
        """Gradient updates per environment step of the run (what its time is mostly made of): each
        learning learner's N updates (--updates-per-step) per N environment steps."""
        per_learner = float(self.flags.get("updates-per-step", self.learners))
        return per_learner * self._learning() / self.learners

    @property
    def updating_learners(self) -> int:
        """Processes of a run that do gradient updates: what it needs of the machine's cores (a serial
        run is one process)."""
        return 1 if self.flags.get("serial") is True else self._learning()


@dataclass(frozen=True)
class RunSpec:
    variant: Variant
    env: str
    seed: int
    env_steps: int
    common: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """The run's name and folder: <variant>__<env>__s<seed>."""
        return f"{self.variant.name}__{self.env}__s{self.seed}"

    def args(self) -> list[str]:
        """deploy/local.sh's flags for this run (the runner adds --run, --run-dir and --endpoint)."""
        out = ["--env", self.env, "--seed", str(self.seed), "--env-steps", str(self.env_steps)]
        for key, value in {**self.common, **self.variant.flags}.items():
            out += flag_args(key, value)
        return out


def flag_args(key: str, value: Any) -> list[str]:
    if isinstance(value, bool):
        return [f"--{key}" if value else f"--no-{key}"]
    if isinstance(value, list):
        return [f"--{key}", *(str(v) for v in value)]
    return [f"--{key}", str(value)]


@dataclass(frozen=True)
class Grid:
    name: str
    envs: list[str]
    seeds: list[int]
    env_steps: int
    variants: list[Variant]
    common: dict[str, Any]
    source: str  # the TOML text, copied into the results folder
    count_degraded: bool = False  # a run that ended with fewer learners than it asked counts as complete

    def narrowed(self, env_steps: int | None = None, seeds: list[int] | None = None,
                 envs: list[str] | None = None) -> Grid:
        """This grid with a smaller budget, or only some of its seeds or envs: a try of a large grid file
        (`experiments run GRID --env-steps 2000 --seeds 0`) before its runs are spent."""
        import dataclasses

        for what, asked, have in (("seeds", seeds, self.seeds), ("envs", envs, self.envs)):
            missing = set(asked or ()) - set(have)
            if missing:
                raise GridError(f"--{what}: {', '.join(map(str, missing))} not in the grid's {what}")
        if env_steps is not None and env_steps < 1:
            raise GridError("--env-steps must be at least 1")
        keep = seeds if seeds is not None else self.seeds
        variants = [dataclasses.replace(v, seeds=tuple(s for s in v.seeds if s in keep) if v.seeds else None)
                    for v in self.variants]
        return dataclasses.replace(self, seeds=list(keep), envs=list(envs or self.envs), variants=variants,
                                   env_steps=env_steps or self.env_steps)

    def runs(self) -> list[RunSpec]:
        """Seed by seed, so that a grid cut short still has every variant on its first seeds."""
        return [RunSpec(v, env, seed, self.env_steps, self.common)
                for seed in self.seeds for env in self.envs for v in self.variants
                if v.seeds is None or seed in v.seeds]


def _check_flags(where: str, flags: Any) -> dict[str, Any]:
    if not isinstance(flags, dict):
        raise GridError(f"{where} must be a table of flags")
    for key, value in flags.items():
        if key in _RESERVED:
            raise GridError(f"{where}.{key}: set by the grid itself (envs, seeds, env_steps) or the runner")
        if not re.fullmatch(r"[a-z][a-z0-9-]*", key):
            raise GridError(f"{where}.{key}: a flag name is lower-case words joined by '-'")
        if isinstance(value, dict) or value is None:
            raise GridError(f"{where}.{key}: a flag's value is a number, string, bool or list")
    return dict(flags)


def parse_grid(text: str, origin: str = "<grid>") -> Grid:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise GridError(f"{origin}: not valid TOML: {exc}") from None
    known = {"name", "envs", "seeds", "env_steps", "flags", "variants", "count_degraded"}
    for key in raw:
        if key not in known:
            raise GridError(f"{origin}: unknown key {key!r} (known: {', '.join(sorted(known))})")
    name = raw.get("name")
    if not isinstance(name, str) or not _NAME.match(name):
        raise GridError(f"{origin}: name must be a folder name of letters, digits, '.', '_' and '-'")
    envs, seeds, steps = raw.get("envs"), raw.get("seeds"), raw.get("env_steps")
    if not isinstance(envs, list) or not envs or not all(isinstance(e, str) and _NAME.match(e) for e in envs):
        raise GridError(f"{origin}: envs must be a non-empty list of env ids")
    if (not isinstance(seeds, list) or not seeds or len(set(seeds)) != len(seeds)
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds)):
        raise GridError(f"{origin}: seeds must be a non-empty list of distinct whole numbers >= 0")
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise GridError(f"{origin}: env_steps must be a whole number >= 1")
    common = _check_flags("flags", raw.get("flags", {}))
    count_degraded = raw.get("count_degraded", False)
    if not isinstance(count_degraded, bool):
        raise GridError(f"{origin}: count_degraded must be true or false")
    table = raw.get("variants")
    if not isinstance(table, dict) or not table:
        raise GridError(f"{origin}: needs at least one [variants.NAME] table")
    variants = []
    for vname, body in table.items():
        if not _NAME.match(vname) or "__" in vname:
            raise GridError(f"variants.{vname}: a variant name is letters, digits, '.', '_', '-' (no '__')")
        if not isinstance(body, dict):
            raise GridError(f"variants.{vname} must be a table of flags")
        body = dict(body)
        label = body.pop("label", vname)
        if not isinstance(label, str):
            raise GridError(f"variants.{vname}.label must be a string")
        own = body.pop("seeds", None)
        if own is not None and (not isinstance(own, list) or not own or not set(own) <= set(seeds)
                                or len(set(own)) != len(own)):
            raise GridError(f"variants.{vname}.seeds must be a non-empty list of distinct seeds of the grid's")
        variants.append(Variant(vname, _check_flags(f"variants.{vname}", body), label,
                                tuple(own) if own is not None else None))
    return Grid(name, list(envs), list(seeds), steps, variants, common, text, count_degraded)


def load_grid(path: str | Path) -> Grid:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise GridError(f"cannot read grid file {p}: {exc.strerror}") from None
    return parse_grid(text, str(p))


MARKER = RUN_MARKER


def marker_of(folder: Path) -> dict | None:
    """A run folder's complete.json, or None (none yet, or unreadable)."""
    import json

    try:
        return json.loads((folder / MARKER).read_text())
    except (OSError, ValueError):
        return None


def counts_as_complete(folder: Path, grid: Grid) -> bool:
    """A run the grid counts: it ended with exit 0, and with every learner it asked for at its end (or the
    grid's count_degraded says a degraded one counts too)."""
    m = marker_of(folder)
    return m is not None and (not m.get("degraded", False) or grid.count_degraded)
