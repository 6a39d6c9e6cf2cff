"""`--config FILE`: a run's flags from a TOML, YAML or JSON file (a run folder's config.json is one).

A file is a flat table of the run's flags, by the flag's name with `-` or `_` (`env-steps = 100000`,
`hidden = [400, 300]`). Its values become the defaults of the parse, over the `--algo`/`--method`/`--env`
presets and under the flags given on the command line, so `--config exp.toml --seed 3` is exp.toml with
seed 3. Every key is checked before anything starts: an unknown key, a value of the wrong type or one
outside its choices gets one line naming the key (an impossible combination then gets the same
message as from the command line, from RunConfig.validate).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

SUFFIXES = {".toml": "TOML", ".yaml": "YAML", ".yml": "YAML", ".json": "JSON"}


class ConfigFileError(ValueError):
    """One line: the file, the key, what is wrong."""


def read_table(path: str | Path) -> dict[str, Any]:
    """The file's top-level table, parsed by its suffix (.toml, .yaml/.yml, .json)."""
    p = Path(path)
    kind = SUFFIXES.get(p.suffix.lower())
    if kind is None:
        raise ConfigFileError(f"--config {path}: unknown file type {p.suffix or '(none)'!r}; "
                              f"use {', '.join(sorted(SUFFIXES))}")
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigFileError(f"--config {path}: cannot read it ({exc.strerror or exc})") from None
    try:
        if kind == "TOML":
            data: Any = tomllib.loads(text)
        elif kind == "YAML":
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as exc:  # each library's own parse error, on one line
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigFileError(f"--config {path}: not valid {kind}: {first}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigFileError(f"--config {path}: must be a table of flags, not a {type(data).__name__}")
    return data


def load(path: str | Path, cls: type) -> dict[str, Any]:
    """The file's values as fields of the dataclass `cls` (checked and converted), by field name."""
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)} - {"config"}
    out: dict[str, Any] = {}
    for raw, value in read_table(path).items():
        key = str(raw).replace("-", "_")
        flag = key.replace("_", "-")
        if key == "config":
            raise ConfigFileError(f"--config {path}: key 'config': a config file cannot name another")
        if key not in fields:
            close = difflib.get_close_matches(key, sorted(fields), n=1)
            hint = f" (did you mean '{close[0].replace('_', '-')}'?)" if close else ""
            raise ConfigFileError(f"--config {path}: unknown key '{raw}'{hint}")
        try:
            out[key] = convert(value, hints[key])
        except (TypeError, ValueError) as exc:
            raise ConfigFileError(f"--config {path}: key '{flag}' {exc}, got {value!r}") from None
    return out


def union_member(tp: Any) -> tuple[Any, bool] | None:
    """For a Union type hint (`X | None`): its first member other than None, and whether None is one of
    its members; None for any other hint."""
    if typing.get_origin(tp) not in (typing.Union, types.UnionType):
        return None
    args = typing.get_args(tp)
    return next(a for a in args if a is not type(None)), type(None) in args


def convert(value: Any, tp: Any) -> Any:
    """`value` as type `tp` (a field's type hint), or TypeError/ValueError saying what it must be."""
    union = union_member(tp)
    if union is not None:
        member, optional = union
        return None if value is None and optional else convert(value, member)
    origin = typing.get_origin(tp)
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices or isinstance(value, bool):
            raise ValueError("must be one of " + ", ".join(map(str, choices)))
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise TypeError("must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError("must be an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise TypeError("must be a number")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise TypeError("must be a string")
        return value
    if origin in (tuple, list):
        params = typing.get_args(tp)
        item_type: Any = params[0] if params else Any
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"must be a list of {getattr(item_type, '__name__', item_type)}")
        items = [convert(v, item_type) for v in value]
        return tuple(items) if origin is tuple else items
    if tp is Any:
        return value
    raise TypeError(f"has a type the file cannot give ({tp})")
