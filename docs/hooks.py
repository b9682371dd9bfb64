"""mkdocs hook: the pages' generated parts.

``docs/scenario-format.md`` holds the marker ``<!-- scenario-keys -->``; at build time it
is replaced by one table per section of a scenario file, read from
:mod:`driftswarm.schema.fields` (the table the reader validates with) and the fault
registry :data:`driftswarm.schema.fault_kinds.FAULT_KINDS`. A key added there appears here.
The faults page's ``<!-- fault-kinds -->`` gets the kinds' part of it, and the
quickstart's ``<!-- readme-python -->`` the README's Python example.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

MARKER = "<!-- scenario-keys -->"
FAULTS_MARKER = "<!-- fault-kinds -->"
README_PYTHON_MARKER = "<!-- readme-python -->"
ROOT = Path(__file__).resolve().parents[1]

SECTION_TITLES = {
    "": ("Top level", ""),
    "agents": ("`[[agents]]`", "agents"),
    "agents.sensor": ("`sensor = { ... }` of an agent", "agents[i].sensor"),
    "edges": ("`[[edges]]`", "edges"),
    "maneuver": ("`[maneuver]`", "maneuver"),
    "run": ("`[run]`", "run"),
    "faults": ("`[[faults]]`: every kind", "faults"),
    "bodies": ("`[bodies]` (and an agent's own `body = { ... }`, the same keys but `sensing`)",
               "bodies"),
}


def _default(key: Any) -> str:
    from driftswarm.schema.fields import REQUIRED

    if key.default is REQUIRED:
        return "**required**"
    if key.default is None:
        return "absent"
    if key.default in ({}, []):
        return "empty"
    if isinstance(key.default, str):
        return f'`"{key.default}"`' if key.default else '`""`'
    return f"`{key.default!r}`"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def key_table(keys: dict[str, Any], prefix: str) -> str:
    """A Markdown table of one section's keys: key, type, unit, default, limits, meaning.

    Parameters
    ----------
    keys : dict of str to Key
        The section, in file order.
    prefix : str
        The dotted prefix the keys are written under (``""`` at the top level).
    """
    rows = ["| key | type | unit | default | limits | meaning |", "|---|---|---|---|---|---|"]
    for name, key in keys.items():
        limits = "; ".join(x for x in (key.limits(), key.also) if x)
        dotted = f"{prefix}.{name}" if prefix else name
        rows.append(f"| `{dotted}` | {key.type} | {_cell(key.unit) or '–'} | {_default(key)} "
                    f"| {_cell(limits) or '–'} | {_cell(key.doc)} |")
    return "\n".join(rows)


def reference() -> str:
    """The whole generated reference (Markdown)."""
    from driftswarm.schema import fields
    from driftswarm.schema.fault_kinds import FAULT_KINDS

    parts = ["Types: " + "; ".join(f"**{name}**: {text}" for name, text in fields.TYPE_DOCS.items())
             + ".", ""]
    for section, keys in fields.SECTIONS.items():
        title, prefix = SECTION_TITLES[section]
        parts += [f"## {title}", "", key_table(keys, prefix), ""]
        if section == "faults":
            parts += ["`kind` is one of: " + ", ".join(f"`{k}`" for k in FAULT_KINDS) + ".", ""]
    parts += ["## Each fault kind's own keys", "", fault_kinds("###")]
    return "\n".join(parts)


def fault_kinds(level: str = "###") -> str:
    """Each fault kind: its effects and its own keys (Markdown, headings at ``level``)."""
    from driftswarm.schema import fields
    from driftswarm.schema.fault_kinds import FAULT_KINDS

    parts = []
    for kind, info in FAULT_KINDS.items():
        own = fields.FAULT_KINDS[kind]
        effects = (f"law: {info.law.value}; agent process: {info.agent.value}; "
                   f"world: {info.body.value}; prediction: {info.rule.value}")
        parts += [f"{level} `{kind}`", "", f"Effects ({effects}).", ""]
        parts += [key_table(own, "faults") if own else "No keys of its own.", ""]
    return "\n".join(parts)


def readme_python() -> str:
    """The README's Python example, as a fenced block (the one a test runs)."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    (block,) = re.findall(r"^```python\n.*?^```$", readme, flags=re.S | re.M)
    return block


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """Replace the markers of the scenario format and faults pages with the generated
    reference."""
    if MARKER in markdown:
        markdown = markdown.replace(MARKER, reference())
    if README_PYTHON_MARKER in markdown:
        markdown = markdown.replace(README_PYTHON_MARKER, readme_python())
    if FAULTS_MARKER in markdown:
        markdown = markdown.replace(FAULTS_MARKER, fault_kinds("###"))
    return markdown
