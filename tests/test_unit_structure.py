"""The code's shape, read from its syntax trees: the roles (learner/, chief/, replay/) meet only on the
wire and import none of each other, and the folders that build on them do so in one direction; no
circle of imports inside a folder; imports counted wherever they are (inside functions, under
TYPE_CHECKING); no class too long to hold in one's head, no part built from the object that owns it, and
no wait on a log line in deploy/ (docs/design.md, "The code")."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = ("chief", "learner", "proto", "replay", "deploy", "experiments")
MAX_CLASS_LINES = 220


def _modules(folder: str) -> dict[str, ast.Module]:
    out = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        out[name] = ast.parse(path.read_text(), str(path))
    return out


def _imports(name: str, tree: ast.Module, known: set[str]) -> set[str]:
    """The modules of `known` that `name` imports, anywhere in it (also under TYPE_CHECKING)."""
    package = name if name in known and any(k.startswith(name + ".") for k in known) else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        found |= {t for t in targets if t in known and t != name}
    return found


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state and (found := visit(m)):
                return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state and (found := visit(n)):
            return found
    return None


# What each folder may import of the others: the roles only proto/ (the wire), deploy/ the learner's checks
# of a run's flags (made before anything starts), experiments/ everything it drives. Nothing else.
BUILDS_ON = {
    "proto": set(),
    "learner": {"proto"},
    "chief": {"proto"},
    "replay": {"proto"},
    "deploy": {"proto", "learner"},
    "experiments": {"proto", "learner", "chief", "replay", "deploy"},
}


def _folder_imports(folder: str) -> dict[str, set[str]]:
    """{other folder: the modules of `folder` that import it}, imports anywhere in a module counted."""
    found: dict[str, set[str]] = {}
    for name, tree in _modules(folder).items():
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                targets = [node.module]
            else:
                continue
            for t in targets:
                top = t.split(".")[0]
                if top in BUILDS_ON and top != folder:
                    found.setdefault(top, set()).add(name)
    return found


@pytest.mark.parametrize("folder", sorted(BUILDS_ON))
def test_a_folder_imports_only_what_it_builds_on(folder):
    wrong = {other: sorted(mods) for other, mods in _folder_imports(folder).items() if other not in BUILDS_ON[folder]}
    assert not wrong, f"{folder}/ imports {wrong}: the roles meet on the wire; the runners build in one direction"


def test_the_folder_rule_sees_an_import_inside_a_function(tmp_path, monkeypatch):
    (tmp_path / "learner").mkdir()
    (tmp_path / "learner" / "x.py").write_text("def f():\n    from replay.buffer import RingBuffer\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    assert _folder_imports("learner") == {"replay": {"learner.x"}}


@pytest.mark.parametrize("folder", FOLDERS)
def test_no_circle_of_imports_inside_a_folder(folder):
    mods = _modules(folder)
    # A package's __init__ re-exporting its modules is not a circle: it is the folder's index.
    graph = {n: {m for m in _imports(n, t, set(mods)) if m != folder} for n, t in mods.items()}
    assert _cycle(graph) is None, f"a circle of imports in {folder}/: {' -> '.join(_cycle(graph) or [])}"


def test_the_circle_finder_finds_one():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None
    tree = ast.parse("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from learner.agent import Learner\n")
    assert _imports("learner.status", tree, {"learner.agent", "learner.status"}) == {"learner.agent"}


@pytest.mark.parametrize("folder", ("chief", "learner", "proto"))
def test_no_class_is_over_220_lines(folder):
    long = [f"{name}.{node.name}: {node.end_lineno - node.lineno + 1} lines"
            for name, tree in _modules(folder).items() for node in ast.walk(tree)
            if isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno + 1 > MAX_CLASS_LINES]
    assert not long, long


def _constructor(func: ast.expr) -> bool:
    """A class by its name (CamelCase), or a registry's entry (`METHODS[cfg.method]`)."""
    if isinstance(func, ast.Subscript):  # a registry, not a private table of functions
        return isinstance(func.value, ast.Name) and not func.value.id.startswith("_")
    name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""
    return name[:1].isupper() and not name.isupper()


@pytest.mark.parametrize("folder", ("chief", "learner", "replay"))
def test_no_part_is_constructed_with_its_owner(folder):
    """A part gets the few things it uses (`Inbox(learners, handlers, on_alive)`), not `Inbox(self)`."""
    def with_self(call: ast.Call) -> bool:
        return any(isinstance(a, ast.Name) and a.id == "self" for a in [*call.args, *(k.value for k in call.keywords)])

    found = [f"{name}:{node.lineno}: {ast.unparse(node)}" for name, tree in _modules(folder).items()
             for node in ast.walk(tree) if isinstance(node, ast.Call) and _constructor(node.func) and with_self(node)]
    assert not found, found


def test_the_owner_finder_finds_one():
    tree = ast.parse("Inbox(self)\nMETHODS[m](self)\nf(self)\n_T['f'](self)\nInbox(self.x)")
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)]
    assert [_constructor(c.func) for c in calls] == [True, True, False, False, True]


def test_deploy_waits_on_no_log_line():
    """Readiness comes from liveliness tokens and statuses; the logs are read only to show them to people."""
    for name, tree in _modules("deploy").items():
        for node in ast.walk(tree):
            if isinstance(node, (ast.While, ast.For)):
                body = ast.unparse(node)
                assert not ("read_text" in body and ".log" in body), f"{name}:{node.lineno} polls a log file"
