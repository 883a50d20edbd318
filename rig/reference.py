"""The scenario reference: every key of a scenario, read from the config types themselves.

Each section of a scenario is a msgspec Struct (``rig.scenario.SECTIONS``) whose fields
carry their type, default and constraints, and a comment in their module (above the
field, or after it). This writes them out as one Markdown page -- key, type, default,
what is allowed (``bus.config.describe``, the words a refused value's error uses), the
comment, and the paper's equations the comment names -- plus the fields of a link's
impairment (``bus.links.impair.LinkImpairment``, with their docstrings). The page is
``docs/scenario-reference.md``; a test holds it against this output, so it cannot go
stale:

    python -m forcerig.rig.reference > docs/scenario-reference.md
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import re
import sys
import textwrap
import tokenize
import typing
from typing import Any

import msgspec

from forcerig.bus.config import MayBeInfinite, describe
from forcerig.bus.links.impair import LINKS, LinkImpairment
from forcerig.rig.scenario import SECTIONS

#: an equation number of the paper as the comments write it: (3.3a), (5.20), (5.9)-(5.10)
EQUATION = re.compile(r"\((\d\.\d+[a-z]?)\)")

#: what a section is for, in a line (the Struct's own docstring says it at more length)
INTRO = """# Scenario reference

A scenario is a TOML file (`scenarios/*.toml`, or any path) of the sections below. Every
key has the default shown; a file names only what it changes. `--set SECTION.KEY=VALUE`
overrides a key on the command line (`--link LINK.FIELD=VALUE` a link's impairment), and
`[variants.NAME]` tables of such overrides make one run per variant. A key that is not
here, a value of the wrong type or outside what is allowed stops the command before
anything starts, naming the file, the key and what is allowed (exit 2).

This page is generated from the config types (`python -m forcerig.rig.reference`); the
"equations" column lists the paper's equations the key's comment names.
"""


def _comments(source: str) -> dict[int, str]:
    """The comment on each line of ``source`` (1-based line numbers), ``#`` stripped."""
    out: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            out[tok.start[0]] = tok.string.lstrip("#").strip()
    return out


def _field_docs(cls: type) -> dict[str, str]:
    """Each field's comment: the comment lines just above it, then the one after it on its
    line; for a dataclass, the string literal under the field (its attribute docstring)."""
    source = textwrap.dedent(inspect.getsource(cls))
    lines = source.splitlines()
    comments = _comments(source)
    body = ast.parse(source).body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for i, node in enumerate(body):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        above: list[str] = []
        n = node.lineno - 1
        while n >= 1 and lines[n - 1].strip().startswith("#"):
            above.insert(0, comments[n])
            n -= 1
        after = [comments[n] for n in range(node.lineno, node.end_lineno + 1) if n in comments]
        text = " ".join(above + after)
        nxt = body[i + 1] if i + 1 < len(body) else None
        if (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            text = " ".join([text, " ".join(nxt.value.value.split())]).strip()
        docs[node.target.id] = text
    return docs


def _type_name(t: Any) -> str:
    """A field's type in a word or two (``msgspec.inspect`` type)."""
    ins = msgspec.inspect
    names = {ins.FloatType: "number", ins.IntType: "integer", ins.BoolType: "bool",
             ins.StrType: "string", ins.DictType: "table", ins.LiteralType: "choice"}
    if isinstance(t, ins.ListType):
        n = t.min_length if t.min_length == t.max_length else None
        return f"list of {n} {_type_name(t.item_type)}s" if n else (
            f"list of {_type_name(t.item_type)}s")
    return next((v for k, v in names.items() if isinstance(t, k)), str(t))


def _cell(text: str) -> str:
    """Text fit for a Markdown table cell."""
    return text.replace("|", "\\|").replace("\n", " ")


def _value(v: Any) -> str:
    """A default as TOML writes it."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'`"{v}"`'
    if isinstance(v, float):
        return f"`{v:g}`"
    if isinstance(v, list):
        return "`[" + ", ".join(_value(x).strip("`") for x in v) + "]`"
    if isinstance(v, dict):
        return "`{}`" if not v else f"`{v}`"
    return f"`{v}`"


def section(name: str, cls: type[msgspec.Struct]) -> str:
    """The Markdown of one section: its docstring, then a row per key."""
    hints = typing.get_type_hints(cls, include_extras=True)
    docs = _field_docs(cls)
    doc = inspect.getdoc(cls) or ""
    out = [f"## `[{name}]`", "", doc, "",
           "| key | type | default | allowed | what it is | equations |",
           "|---|---|---|---|---|---|"]
    for f in msgspec.inspect.type_info(cls).fields:  # type: ignore[union-attr]
        infinite = any(isinstance(m, MayBeInfinite)
                       for m in getattr(hints[f.name], "__metadata__", ()))
        default = f.default if f.default is not msgspec.NODEFAULT else f.default_factory()
        text = docs.get(f.name, "")
        eqs = ", ".join(dict.fromkeys(f"({e})" for e in EQUATION.findall(text)))
        out.append(f"| `{name}.{f.name}` | {_type_name(f.type)} | {_value(default)} | "
                   f"{_cell(describe(f.type, infinite))} | {_cell(text)} | {eqs} |")
    return "\n".join(out) + "\n"


def impairment() -> str:
    """The Markdown of a link's impairment table (``[link.command]``, ...)."""
    docs = _field_docs(LinkImpairment)
    out = ["## `[link.LINK]`: a link's impairment", "",
           f"LINK is one of {', '.join(f'`{n}`' for n in LINKS)}. "
           + " ".join((inspect.getdoc(LinkImpairment) or "").split()), "",
           "A time is seconds, or a string with its unit (`\"2ms\"`, `\"500us\"`); a "
           "probability is a number in [0, 1] or a string such as `\"1%\"`. `burst = "
           "\"ge_p:ge_r\"` (or `[ge_p, ge_r]`, optionally with `ge_loss_bad` and "
           "`ge_loss_good` after them) sets the Gilbert-Elliott chain in one key; on the "
           "command line `--link command.jitter=0.5ms:normal` gives a jitter and its "
           "distribution at once.", "",
           "| key | default | what it is |", "|---|---|---|"]
    for f in dataclasses.fields(LinkImpairment):
        out.append(f"| `link.LINK.{f.name}` | {_value(f.default)} | "
                   f"{_cell(docs.get(f.name, ''))} |")
    return "\n".join(out) + "\n"


def reference() -> str:
    """The whole page."""
    parts = [INTRO]
    for name, cls in SECTIONS.items():
        parts.append(section(name, cls))
        if name == "link":
            parts.append(impairment())
    parts.append("## `[variants.NAME]`\n\nA table of overrides in the same sections "
                 "(`[variants.x2.controller] kp_scale = 2`): `forcerig run` runs each "
                 "variant and names its log `<out>.NAME.mcap`. `--set` wins over a "
                 "variant's value.\n")
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    """``python -m forcerig.rig.reference``: print the page."""
    if argv if argv is not None else sys.argv[1:]:
        print("usage: python -m forcerig.rig.reference > docs/scenario-reference.md",
              file=sys.stderr)
        return 2
    sys.stdout.write(reference())
    return 0


if __name__ == "__main__":
    sys.exit(main())
