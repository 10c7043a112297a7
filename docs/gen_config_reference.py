"""Writes ``docs/config_reference.md`` from the config dataclasses.

    python docs/gen_config_reference.py          # rewrite docs/config_reference.md
    python docs/gen_config_reference.py --check  # exit 1 if the committed file is stale

Sources: :class:`mpo_jax.configs.RunConfig` and the ``Config`` class, ``PRESETS``,
``default_run_overrides()`` and ``LEGACY_DEFAULTS`` of every module in
:data:`mpo_jax.agents.registry.KNOWN_ALGORITHMS`. A field's meaning is its comment in
the source: the comment block directly above it and the comment at the end of its line,
joined. In a comment block that starts a paragraph (a blank line or the class line above
it), the first line is a section heading, not part of the field's meaning, when it is the
block's only line or ends with a full stop. A subclass field without a comment of its own
(NPG's ``line_search``) takes its parent's.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import inspect
import io
import re
import sys
import textwrap
import tokenize
import typing
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "config_reference.md"
REGENERATE = "python docs/gen_config_reference.py"


@dataclasses.dataclass
class FieldDoc:
    name: str
    type: str
    default: typing.Any
    meaning: str
    section: str | None  # the heading comment above the field's group, if any


def _source_comments(cls: type) -> tuple[dict[str, tuple[str, str | None]], str]:
    """``{field: (meaning, section)}`` for the fields a class body defines, and its source path."""
    path = inspect.getsourcefile(cls)
    lines, first = inspect.getsourcelines(cls)
    source = textwrap.dedent("".join(lines))
    comments: dict[int, str] = {}  # 1-based line in ``source`` -> comment text
    code_lines: set[int] = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
                              tokenize.ENDMARKER):
            for line in range(tok.start[0], tok.end[0] + 1):
                code_lines.add(line)
    text_lines = source.splitlines()
    body = ast.parse(source).body[0].body  # the class body
    out: dict[str, tuple[str, str | None]] = {}
    section = None
    for node in body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        if "ClassVar" in ast.unparse(node.annotation):
            continue
        # The block of comment-only lines directly above the field.
        block: list[str] = []
        line = node.lineno - 1
        while line >= 1 and line in comments and line not in code_lines:
            block.insert(0, comments[line])
            line -= 1
        above = text_lines[line - 1].strip() if line >= 1 else ""
        starts_paragraph = line < 1 or above == "" or above.startswith("class ")
        if block and starts_paragraph and (len(block) == 1 or block[0].endswith(".")):
            section = block[0].rstrip(".")
            block = block[1:]
        trailing = comments.get(node.end_lineno) if node.end_lineno in code_lines else None
        meaning = " ".join(block + ([trailing] if trailing else []))
        out[node.target.id] = (meaning, section)
    return out, _repo_path(path)


def _repo_path(path: str) -> str:
    """``mpo_jax/...`` for a file of the package, wherever it is installed."""
    import mpo_jax

    top = Path(mpo_jax.__file__).resolve().parents[1]
    try:
        return Path(path).resolve().relative_to(top).as_posix()
    except ValueError:
        return Path(path).name


def _type_str(tp: typing.Any) -> str:
    if isinstance(tp, str):
        return tp
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


def field_docs(cls: type) -> tuple[list[FieldDoc], str]:
    """The documented fields of a config dataclass, in definition order, and its source file."""
    per_class = [(klass, *_source_comments(klass)) for klass in cls.__mro__
                 if dataclasses.is_dataclass(klass)]
    docs = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        meaning, section = "", None
        for _, comments, _ in per_class:  # the subclass first, then its parents
            if f.name in comments:
                meaning, section = comments[f.name]
                if meaning:
                    break
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = dataclasses.MISSING
        docs.append(FieldDoc(f.name, _type_str(f.type), default, meaning, section))
    return docs, per_class[0][2]


def _md(text: str) -> str:
    """A comment or docstring as one Markdown table cell (RST ``x`` -> `x`, pipes escaped)."""
    text = re.sub(r"``([^`]+)``", r"`\1`", text)
    return text.replace("|", "\\|")


def _value(value: typing.Any) -> str:
    return "required" if value is dataclasses.MISSING else f"`{value!r}`"


def _docstring(obj: typing.Any) -> str:
    doc = inspect.getdoc(obj) or ""
    paragraphs = [" ".join(p.split()) for p in doc.split("\n\n") if p.strip()]
    return "\n\n".join(re.sub(r":(?:class|func|mod|data):`~?([^`]+)`", r"`\1`",
                              re.sub(r"``([^`]+)``", r"`\1`", p)) for p in paragraphs)


def _field_table(docs: list[FieldDoc]) -> list[str]:
    rows = ["| key | type | default | meaning |", "|---|---|---|---|"]
    section = None
    for d in docs:
        if d.section and d.section != section:
            rows.append(f"| **{_md(d.section)}** | | | |")
            section = d.section
        rows.append(f"| `{d.name}` | `{_md(d.type)}` | {_value(d.default)} | {_md(d.meaning)} |")
    return rows


def _overrides(values: typing.Mapping[str, typing.Any]) -> str:
    return ", ".join(f"`{k}={v!r}`" for k, v in values.items()) or "-"


def _algorithms() -> list[tuple[str, typing.Any]]:
    from mpo_jax.agents.registry import KNOWN_ALGORITHMS

    return [(name, importlib.import_module(f"mpo_jax.agents.{name}")) for name in KNOWN_ALGORITHMS]


def render() -> str:
    """The whole of ``docs/config_reference.md``."""
    from mpo_jax.configs import RunConfig

    algos = _algorithms()
    out = [
        "# Configuration reference",
        "",
        f"<!-- Generated by docs/gen_config_reference.py from the config dataclasses: do not edit by hand; "
        f"after changing a config, run `{REGENERATE}`. -->",
        "",
        "Every key below can be set with `mpo-jax train --set key=value` (values are parsed by the "
        "field's type: `--set policy_hidden_sizes=256,256`, `--set policy_target_update_period=none`) "
        "and in a sweep file's `[run]` and `[config]` tables. A key both configs have is written "
        "`run.key` or `algo.key`. Configs are frozen dataclasses that check themselves and name the "
        "field and its allowed values on error. The order of precedence is: the class defaults, then "
        "the algorithm's defaults for a bare run (below), then the preset (`--preset`), then `--set`.",
        "",
        "`--preset auto` (the default) is `cpu` on a machine without an accelerator and `gpu` "
        "otherwise; `--preset none` applies no preset.",
        "",
        "Contents: [`RunConfig`](#runconfig) and, per algorithm, "
        + ", ".join(f"[`{name}`](#{name})" for name, _ in algos) + ".",
        "",
    ]

    run_docs, run_path = field_docs(RunConfig)
    out += ["## RunConfig", "", f"`mpo_jax.configs.RunConfig` (`{run_path}`). {_docstring(RunConfig)}", ""]
    out += _field_table(run_docs)
    run_defaults = {name: (module.default_run_overrides() if hasattr(module, "default_run_overrides") else {})
                    for name, module in algos}
    changed = [d for d in run_docs if any(d.name in v for v in run_defaults.values())]
    out += ["", "What each algorithm's bare run (`mpo-jax train --algo NAME`, no `--set`) uses instead of "
            "the class default:", ""]
    out += ["| key | class default | " + " | ".join(f"`{n}`" for n, _ in algos) + " |",
            "|---|---|" + "---|" * len(algos)]
    for d in changed:
        cells = [_value(run_defaults[n][d.name]) if d.name in run_defaults[n] else "" for n, _ in algos]
        out.append(f"| `{d.name}` | {_value(d.default)} | " + " | ".join(cells) + " |")
    out.append("")

    documented: dict[type, str] = {}
    for name, module in algos:
        cls = module.Config
        docs, path = field_docs(cls)
        out += [f"## {name}", ""]
        parent = next((p for p in cls.__mro__[1:] if p in documented), None)
        if parent is not None:
            parent_docs = {d.name: d for d in field_docs(parent)[0]}
            differ = [d for d in docs if d.name not in parent_docs or parent_docs[d.name].default != d.default
                      or parent_docs[d.name].type != d.type]
            same = len(differ) == 0 and set(parent_docs) == {d.name for d in docs}
            out += [f"`{cls.__module__}.{cls.__name__}` (`{path}`), a subclass of `{parent.__name__}` "
                    f"([`{documented[parent]}`](#{documented[parent]})): {_docstring(module)}", ""]
            if not same:
                out += ["Keys whose default differs from its parent's:", ""]
                out += _field_table([dataclasses.replace(d, section=None) for d in differ])
                out.append("")
        else:
            module_doc = _docstring(sys.modules[cls.__module__])
            out += [f"`{cls.__module__}.{cls.__name__}` (`{path}`). {module_doc}", ""]
            out += _field_table(docs)
            out.append("")
        documented.setdefault(cls, name)
        legacy = getattr(cls, "LEGACY_DEFAULTS", None) or {}
        if legacy:
            out += ["A run or checkpoint saved before one of these keys existed resumes and evaluates "
                    f"with the value it was trained with: {_overrides(legacy)}.", ""]
        presets = getattr(module, "PRESETS", {}) or {}
        if presets:
            out += [f"Presets of `{name}` (applied under `--set`):", "", "| preset | run keys | algorithm keys |",
                    "|---|---|---|"]
            for preset, parts in presets.items():
                out.append(f"| `{preset}` | {_overrides(parts.get('run', {}))} | "
                           f"{_overrides(parts.get('algo', {}))} |")
            out.append("")
    return "\n".join(out).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the file differs from what would be written")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        if not OUT.exists() or OUT.read_text() != text:
            print(f"{OUT.relative_to(ROOT)} is stale; run: {REGENERATE}", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
