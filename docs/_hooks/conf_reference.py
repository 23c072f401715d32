"""MkDocs hook: the configuration reference, generated from ``conf/`` at every build.

The marker ``<!-- conf-reference -->`` in a page is replaced by one section per option group and
one table per YAML file: every key with its value and the comment the file gives it. So the
reference cannot drift from the configs; ``tests/test_docs.py`` checks that the tables hold every
key ``yaml.safe_load`` finds.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CONF = ROOT / "conf"
MARKER = "<!-- conf-reference -->"
# Groups in the order a reader meets them; any other folder follows, sorted.
ORDER = ["algo", "dist", "env", "model", "logger", "experiment", "tuned", "algo_env", "algo_dist"]
SKIP = {"hydra/help"}  # the text of `beta-rl --help`, not configuration

_KEY = re.compile(r"^(?P<indent> *)(?P<key>[+~]?[A-Za-z_][\w.@/-]*):(?P<rest>.*)$")
_ITEM = re.compile(r"^(?P<indent> *)- (?P<item>.*)$")


@dataclass
class Row:
    """One key of a YAML file: its dotted path, its value as written and its comment."""

    path: str
    value: str
    comment: list[str] = field(default_factory=list)
    leaf: bool = True


@dataclass
class ConfFile:
    """A parsed YAML file: its package, header comment, ``defaults`` entries and rows."""

    name: str
    package: str
    header: list[str]
    defaults: list[tuple[str, str]]
    rows: list[Row]


def _split_comment(text: str) -> tuple[str, str | None, int]:
    """``value  # comment`` → (value, comment, column of ``#``); a ``#`` inside quotes is text."""
    quote = None
    for i, ch in enumerate(text):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or text[i - 1] in " \t"):
            return text[:i].strip(), text[i + 1 :].strip(), i
    return text.strip(), None, -1


def parse(path: Path, group: str) -> ConfFile:
    """Read one YAML file of ``conf/`` line by line, keeping the comments."""
    lines = path.read_text().splitlines()
    package = group.replace("/", ".")
    header: list[str] = []
    defaults: list[tuple[str, str]] = []
    rows: list[Row] = []
    stack: list[tuple[int, str]] = []  # (indent, key) of the enclosing mappings
    pending: list[str] = []  # comment lines above the next key
    last: Row | None = None
    last_col = -1  # column of the last row's inline comment (for continuation lines)
    in_defaults = False
    seen_key = False
    list_indent: int | None = None  # the indent of the key whose block list is being read
    for line in lines:
        stripped = line.strip()
        if not stripped:
            pending = [] if seen_key else pending
            last_col = -1 if seen_key else last_col
            continue
        if stripped.startswith("#"):
            text = stripped[1:].strip()
            if text.startswith("@package"):
                package = text.split(maxsplit=1)[1].strip()
                package = "" if package == "_global_" else package
            elif not seen_key:
                header.append(text)
            elif last is not None and line.index("#") == last_col:
                last.comment.append(text)
            elif in_defaults and defaults and line.index("#") == last_col:
                name, comment = defaults[-1]
                defaults[-1] = (name, f"{comment} {text}".strip())
            else:
                pending.append(text)
            continue
        item = _ITEM.match(line)
        if item and in_defaults:
            entry, comment, col = _split_comment(item["item"])
            defaults.append((entry, comment or ""))
            last_col = col + len(item["indent"]) + 2 if comment else -1
            last = None
            continue
        indent_now = len(line) - len(line.lstrip())
        if list_indent is not None and indent_now > list_indent:
            continue  # an item of a block list, or its continuation
        list_indent = None
        if item and last is not None and not last.value and not last.leaf:
            # A block list (`key:` then `- item` lines): the key is a leaf whose value is the list
            last.leaf, last.value = True, "[...]"
            list_indent = stack.pop()[0] if stack else 0
            continue
        key = _KEY.match(line)
        if not key:  # a list item or a continued value: part of the row above
            continue
        seen_key = True
        indent = len(key["indent"])
        while stack and stack[-1][0] >= indent:
            stack.pop()
        name = key["key"]
        if indent == 0 and name == "defaults":
            in_defaults, last, pending = True, None, []
            continue
        in_defaults = False
        value, comment, col = _split_comment(key["rest"])
        prefix = [package] if package else []
        dotted = ".".join([*prefix, *(k for _, k in stack), name])
        row = Row(dotted, value, [*pending, *([comment] if comment else [])], leaf=bool(value))
        rows.append(row)
        pending = []
        last, last_col = row, (col + len(line) - len(key["rest"]) if comment else -1)
        if not value:
            stack.append((indent, name))
    return ConfFile(path.stem, package, header, defaults, rows)


def conf_files() -> list[tuple[str, list[Path]]]:
    """``(group, yaml files)`` for ``config.yaml`` (group ``""``) and every option group."""
    groups: dict[str, list[Path]] = {"": [CONF / "config.yaml"]}
    for path in sorted(CONF.rglob("*.yaml")):
        group = path.parent.relative_to(CONF).as_posix()
        if group != "." and group not in SKIP:
            groups.setdefault(group, []).append(path)
    rank = {g: i for i, g in enumerate(ORDER)}
    return sorted(groups.items(), key=lambda kv: (kv[0] != "", rank.get(kv[0], len(ORDER)), kv[0]))


def _cell(text: str) -> str:
    return text.replace("|", "\\|") if text else ""


def _prose(text: str) -> str:
    """A comment as table text: pipes escaped, ``<run_dir>`` shown rather than read as HTML."""
    return _cell(text).replace("<", "&lt;").replace(">", "&gt;")


def _code(text: str) -> str:
    return f"`{text}`" if text else ""


def render() -> str:
    """The whole reference as Markdown."""
    out: list[str] = []
    for group, paths in conf_files():
        title = "`config.yaml`: the root config" if not group else f"`{group}`"
        out += [f"## {title}", ""]
        for path in paths:
            conf = parse(path, group)
            if group:
                out += [f"### `{group}={conf.name}`", ""]
            if conf.header:
                out += [_prose(" ".join(conf.header)).replace("\\|", "|"), ""]
            if conf.defaults:
                out += ["| defaults entry | comment |", "| --- | --- |"]
                out += [f"| `{_cell(e)}` | {_prose(c)} |" for e, c in conf.defaults]
                out.append("")
            if conf.rows:
                out += ["| key | value | comment |", "| --- | --- | --- |"]
                for row in conf.rows:
                    comment = _prose(" ".join(row.comment))
                    out.append(f"| `{row.path}` | {_code(_cell(row.value))} | {comment} |")
                out.append("")
    return "\n".join(out)


def on_page_markdown(markdown: str, page, config, files) -> str:  # noqa: ARG001
    """MkDocs event: fill the marker with the generated reference."""
    return markdown.replace(MARKER, render()) if MARKER in markdown else markdown
