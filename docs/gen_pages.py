"""Pages the site builds from the code, so that they cannot drift from it (mkdocs-gen-files runs this):

- reference/config.md: every flag of a run, from the config dataclasses' own field docstrings
  (proto/config.py), with the default a run gets before its --algo, --method and --env presets;
- protocol.md: proto/README.md, the protocol for third parties, as the package holds it.
"""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import mkdocs_gen_files

ROOT = Path(__file__).resolve().parents[1]
SECTIONS = ["RunFlags", "AlgoFlags", "MethodFlags", "TransportFlags", "DeploymentFlags"]


def field_docs() -> dict[str, list[tuple[str, str]]]:
    """Per flags class of proto/config.py, its fields in order with the docstring under each."""
    tree = ast.parse((ROOT / "proto" / "config.py").read_text())
    out: dict[str, list[tuple[str, str]]] = {}
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name in SECTIONS:
            fields, body = [], node.body
            for k, stmt in enumerate(body):
                if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
                    doc = ""
                    nxt = body[k + 1] if k + 1 < len(body) else None
                    value = nxt.value if isinstance(nxt, ast.Expr) else None
                    if isinstance(value, ast.Constant) and isinstance(value.value, str):
                        doc = " ".join(value.value.split())
                    fields.append((stmt.target.id, doc))
            out[node.name] = fields
    return out


def class_doc(name: str) -> str:
    tree = ast.parse((ROOT / "proto" / "config.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.ClassDef) and node.name == name:
            return " ".join((ast.get_docstring(node) or "").split())
    return ""


def config_page() -> str:
    from proto.config import RunConfig

    defaults = {f.name: f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
                for f in dataclasses.fields(RunConfig)}
    lines = ["# Every flag of a run", "",
             "Generated from the field docstrings of `proto/config.py` when the site is built. The default is",
             "the dataclass's own, before the `--algo`, `--method` and `--env` presets "
             "([Presets](../configuration.md#presets)); `deploy/local.sh --help` shows a run's resolved values.", ""]
    for section, fields in field_docs().items():
        lines += [f"## {section}", "", class_doc(section), "", "| flag | default | what |", "|---|---|---|"]
        for name, doc in fields:
            default = defaults.get(name)
            shown = "" if default is None else f"`{default!r}`"
            lines.append(f"| `--{name.replace('_', '-')}` | {shown} | {doc.replace('|', '&#124;')} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def protocol_page() -> str:
    text = (ROOT / "proto" / "README.md").read_text()
    # Its links to the package's own files: the files' names as code (they are not pages of the site).
    return re.sub(r"\[([^\]]+)\]\(([a-z_]+\.py)\)", r"`proto/\2`", text)


with mkdocs_gen_files.open("reference/config.md", "w") as f:
    f.write(config_page())
with mkdocs_gen_files.open("protocol.md", "w") as f:
    f.write(protocol_page())
