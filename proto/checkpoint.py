"""Checkpoint files, written so that a crash at any instant never leaves one that loads wrong.

A checkpoint is a folder of data files and a `checkpoint.json` marker. Every file is written to a
temporary name, flushed to disk and renamed into place; the marker (the run's config digest, each
file's SHA-256, what the checkpoint holds) is written the same way, last. A checkpoint without its
marker, or whose files do not match it, or written by a run with other flags, is never loaded.
Writing a new one replaces the old one only once the new marker is in place.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from proto.codec import SCHEMA_VERSION

MARKER = "checkpoint.json"  # not a run folder's complete.json (proto/runinfo.py): a checkpoint's own
FORMAT = SCHEMA_VERSION  # a checkpoint holds encoded messages: it is read by their version only


class CheckpointError(RuntimeError):
    """A checkpoint that exists but cannot be loaded: the message says why."""


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_file(path: Path, write: Callable[[Any], None]) -> str:
    """Write `path` atomically (`write(f)` into a temporary file, fsync, rename); its SHA-256."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return sha256_of(path)


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save(folder: Path, files: dict[str, Callable[[Any], None]], meta: dict, digest: str) -> Path:
    """A new checkpoint in `folder`: each file written by its writer, then the marker. The previous
    checkpoint stays loadable until the new marker is in place (it lives in `folder`.old meanwhile)."""
    folder = Path(folder)
    staging = folder.with_name(folder.name + ".new")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    sums = {name: write_file(staging / name, writer) for name, writer in files.items()}
    marker = {**meta, "format": FORMAT, "config_digest": digest, "files": sums,
              "written": time.strftime("%Y-%m-%dT%H:%M:%S")}
    write_file(staging / MARKER, lambda f: f.write(json.dumps(marker, indent=2).encode()))
    _fsync_dir(staging)
    old = folder.with_name(folder.name + ".old")
    if old.exists():
        shutil.rmtree(old)
    if folder.exists():
        os.replace(folder, old)
    os.replace(staging, folder)
    _fsync_dir(folder.parent)
    shutil.rmtree(old, ignore_errors=True)
    return folder


def find(folder: Path) -> Path | None:
    """The complete checkpoint of `folder`: itself, or the previous one if a save was cut between its
    two renames; None if there is none."""
    for cand in (Path(folder), Path(folder).with_name(Path(folder).name + ".old")):
        if (cand / MARKER).is_file():
            return cand
    return None


def load_marker(folder: Path, digest: str) -> dict:
    """The marker of the checkpoint in `folder`, after checking the config digest and every file's sum."""
    marker = json.loads((folder / MARKER).read_text())
    if marker.get("format", 1) != FORMAT:  # it holds messages (kept transitions, the guide) of its version
        raise CheckpointError(f"the checkpoint in {folder} is of format {marker.get('format', 1)} (protocol "
                              f"version {marker.get('format', 1)}); this version reads format {FORMAT} only: "
                              "go on with the version that wrote it, or start the run afresh")
    if marker.get("config_digest") != digest:
        raise CheckpointError(f"the checkpoint in {folder} was written by a run with other flags "
                              f"(config digest {marker.get('config_digest')}, this run's {digest})")
    for name, want in marker.get("files", {}).items():
        path = folder / name
        if not path.is_file() or sha256_of(path) != want:
            raise CheckpointError(f"the checkpoint in {folder} is damaged: {name} does not match its marker")
    return marker
