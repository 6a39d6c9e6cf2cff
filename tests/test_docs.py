"""The documentation site (mkdocs.yml, docs/) builds with every warning an error, a broken link fails
it, the generated flag reference holds every flag, and the README is a front page whose links resolve."""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import ROOT

from proto.config import RunConfig

ENV = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "DISABLE_MKDOCS_2_WARNING": "true"}


def build(root: Path, site: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(site)], cwd=root,
                          capture_output=True, text=True, env=ENV, timeout=300)


def test_the_site_builds_strict_with_every_page_and_every_flag(tmp_path):
    p = build(ROOT, tmp_path / "site")
    assert p.returncode == 0, p.stdout + p.stderr
    nav = re.findall(r":\s*([\w/.-]+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.M)
    for page in nav:
        html = tmp_path / "site" / ("index.html" if page == "index.md" else page[:-3] + "/index.html")
        assert html.is_file(), page
    flags = (tmp_path / "site" / "reference" / "config" / "index.html").read_text()
    for f in dataclasses.fields(RunConfig):
        if f.name not in ("config", "id"):
            assert f"--{f.name.replace('_', '-')}" in flags, f.name


def test_a_broken_link_fails_the_build(tmp_path):
    copy = tmp_path / "repo"
    shutil.copytree(ROOT / "docs", copy / "docs")
    shutil.copy(ROOT / "mkdocs.yml", copy)
    for part in ("proto",):  # what the generated pages read
        (copy / part).symlink_to(ROOT / part)
    with open(copy / "docs" / "speed.md", "a") as f:
        f.write("\nSee [the page that is not there](nowhere.md).\n")
    p = build(copy, tmp_path / "site")
    assert p.returncode != 0 and "nowhere.md" in p.stdout + p.stderr, p.stdout + p.stderr


def test_the_readme_is_a_front_page_whose_links_resolve():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    for cmd in ("`deploy/local.sh`", "`deploy/setup.sh && .venv/bin/python -m pytest`", "`deploy/setup.sh`",
                "mkdocs serve"):
        assert cmd in text, cmd
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target
