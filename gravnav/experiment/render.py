"""A report as a list of blocks, rendered to Markdown and to one self-contained HTML page.

The report module says *what* a run report holds; this module says how it looks.
Both renderings come from the same blocks, so ``report.md`` and ``report.html``
always carry the same content. Inline text may use two Markdown marks, ```code```
and ``**bold**``; the HTML renderer translates them after escaping everything else
(stdlib :mod:`html`, no Markdown package). Figures are referenced by relative path
in Markdown and embedded as base64 ``data:`` URIs in HTML; the page has inline CSS
and no external asset, so it opens anywhere, offline, from a mail attachment.
"""

from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from pathlib import Path


@dataclass(frozen=True)
class Heading:
    """A section title; ``level`` 1 is the page title."""

    level: int
    text: str


@dataclass(frozen=True)
class Paragraph:
    """A paragraph of inline text."""

    text: str


@dataclass(frozen=True)
class Bullets:
    """A bulleted list of inline texts."""

    items: tuple[str, ...]


@dataclass(frozen=True)
class Table:
    """A table of inline texts; ``numeric[i]`` right-aligns column ``i``."""

    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    numeric: tuple[bool, ...] = field(default=())


@dataclass(frozen=True)
class Figure:
    """A PNG image with a short title (its alternative text) and a caption.

    ``path`` is absolute or relative to the report's folder.
    """

    path: Path
    title: str
    caption: str


@dataclass(frozen=True)
class Details:
    """A collapsed block of preformatted text (e.g. the resolved config as JSON)."""

    summary: str
    text: str
    lang: str = ""


Block = Heading | Paragraph | Bullets | Table | Figure | Details

_CODE = re.compile(r"`([^`]+)`")
_BOLD = re.compile(r"\*\*(.+?)\*\*")


def inline_html(text: str) -> str:
    """Escape ``text`` for HTML, then turn ```code``` and ``**bold**`` into elements."""
    parts = _CODE.split(text)  # odd indices are code spans
    out = []
    for i, part in enumerate(parts):
        if i % 2:
            out.append(f"<code>{html.escape(part)}</code>")
        else:
            out.append(_BOLD.sub(r"<strong>\1</strong>", html.escape(part)))
    return "".join(out)


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _relative(path: Path, base: Path) -> str:
    path = Path(path)
    try:
        return path.resolve().relative_to(base.resolve()).as_posix()
    except ValueError:
        return path.as_posix()


def to_markdown(blocks: list[Block], base: Path) -> str:
    """The Markdown text of ``blocks``; figure paths relative to ``base`` (the report's folder)."""
    lines: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            lines += ["#" * b.level + " " + b.text, ""]
        elif isinstance(b, Paragraph):
            lines += [b.text, ""]
        elif isinstance(b, Bullets):
            lines += [f"- {item}" for item in b.items] + [""]
        elif isinstance(b, Table):
            num = b.numeric or (False,) * len(b.header)
            lines.append("| " + " | ".join(_md_cell(h) for h in b.header) + " |")
            lines.append("|" + "|".join("---:" if n else "---" for n in num) + "|")
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in b.rows]
            lines.append("")
        elif isinstance(b, Figure):
            rel = _relative(b.path, base)
            lines += [f"![{_md_cell(b.title)}]({rel})", "", f"*{b.caption}*", ""]
        elif isinstance(b, Details):
            lines += ["<details>", f"<summary>{html.escape(b.summary)}</summary>", "", f"```{b.lang}", b.text.rstrip("\n"),
                      "```", "", "</details>", ""]
        else:
            raise TypeError(f"not a report block: {b!r}")
    return "\n".join(lines)


CSS = """
body { font-family: -apple-system, "Segoe UI", Roboto, Helvetica, Arial, sans-serif; color: #1b1f24;
       max-width: 1180px; margin: 2em auto; padding: 0 1.2em; line-height: 1.5; }
h1 { font-size: 1.7em; border-bottom: 2px solid #d0d7de; padding-bottom: .3em; }
h2 { font-size: 1.35em; border-bottom: 1px solid #d0d7de; padding-bottom: .2em; margin-top: 2em; }
h3 { font-size: 1.1em; margin-top: 1.5em; }
code { font-family: ui-monospace, Menlo, Consolas, monospace; font-size: .9em; background: #f3f4f6;
       padding: .1em .3em; border-radius: 4px; }
table { border-collapse: collapse; margin: 1em 0; font-size: .88em; display: block; overflow-x: auto; }
th, td { border: 1px solid #d0d7de; padding: .3em .6em; white-space: nowrap; }
th { background: #f3f4f6; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr:nth-child(even) td { background: #fafbfc; }
figure { margin: 1.5em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #e5e7eb; }
figcaption { color: #57606a; font-size: .9em; margin-top: .4em; }
details { margin: 1em 0; }
summary { cursor: pointer; font-weight: 600; }
pre { background: #f6f8fa; padding: 1em; overflow-x: auto; font-size: .82em; border-radius: 6px; }
p.missing { color: #9a6700; }
"""


def _data_uri(path: Path) -> str | None:
    try:
        return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")
    except OSError:
        return None


def to_html(blocks: list[Block], title: str, base: Path) -> str:
    """One self-contained HTML page of ``blocks``: inline CSS, figures embedded as base64 PNG."""
    body: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            body.append(f"<h{b.level}>{inline_html(b.text)}</h{b.level}>")
        elif isinstance(b, Paragraph):
            body.append(f"<p>{inline_html(b.text)}</p>")
        elif isinstance(b, Bullets):
            body.append("<ul>" + "".join(f"<li>{inline_html(i)}</li>" for i in b.items) + "</ul>")
        elif isinstance(b, Table):
            num = b.numeric or (False,) * len(b.header)
            head = "".join(f"<th>{inline_html(h)}</th>" for h in b.header)
            rows = "".join(
                "<tr>" + "".join(f'<td class="num">{inline_html(c)}</td>' if n else f"<td>{inline_html(c)}</td>"
                                 for c, n in zip(row, num)) + "</tr>"
                for row in b.rows
            )
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif isinstance(b, Figure):
            path = b.path if Path(b.path).is_absolute() else Path(base) / b.path
            uri = _data_uri(path)
            if uri is None:
                body.append(f'<p class="missing">Figure missing: {html.escape(str(b.path))}</p>')
            else:
                body.append(f'<figure><img src="{uri}" alt="{html.escape(b.title)}">'
                            f"<figcaption>{inline_html(b.caption)}</figcaption></figure>")
        elif isinstance(b, Details):
            body.append(f"<details><summary>{html.escape(b.summary)}</summary><pre><code>{html.escape(b.text)}"
                        "</code></pre></details>")
        else:
            raise TypeError(f"not a report block: {b!r}")
    return (
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
        "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
        f"<title>{html.escape(title)}</title>\n<style>{CSS}</style>\n</head>\n<body>\n"
        + "\n".join(body)
        + "\n</body>\n</html>\n"
    )
