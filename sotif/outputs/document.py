"""The documents sotif writes — the evaluation report (Markdown and HTML), the run report (HTML) and
the built-in ensemble's model card (Markdown) — as one list of blocks rendered by one writer.

A document is a sequence of :class:`Heading`, :class:`Paragraph`, :class:`Bullets`, :class:`Table`
and :class:`Figure`; :func:`markdown` and :func:`html` render the same list, so the two forms of a
report cannot say different things, and escaping lives in one place. Paragraph and list text may
hold inline ``code`` in backticks and line breaks (kept as they are in the Markdown).

Why a block model and not jinja2: the three documents use five kinds of element, and their
content is computed (tables of formatted numbers, conditional sections) rather than laid out
around a few values. Templates would split each document between Python and a template file and
add a core dependency (jinja2 is not installed with sotif) for what is about a hundred lines here.

Numbers in documents go through :func:`format_value`, the one formatter of table cells and prose.
"""

from __future__ import annotations

import base64
import html as _html
import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Heading:
    text: str
    level: int = 2


@dataclass(frozen=True)
class Paragraph:
    text: str


@dataclass(frozen=True)
class Bullets:
    """A bulleted list; an item's further lines are indented under its bullet in the Markdown."""

    items: Sequence[str]


@dataclass(frozen=True)
class Table:
    header: Sequence[str]
    rows: Sequence[Sequence[str]]


@dataclass(frozen=True)
class Figure:
    """A PNG picture: embedded in the HTML (the page needs no other file), linked as ``file`` — written
    beside the document — in the Markdown, where ``alt`` is all the text it shows. ``caption``, when
    given, is shown under the picture in the HTML."""

    png: bytes
    alt: str
    caption: str = ""
    file: str = ""


Block = Heading | Paragraph | Bullets | Table | Figure

STYLE = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
         "table{border-collapse:collapse;margin:1em 0;font-size:13px}"
         "td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}th{background:#eee}"
         "img{max-width:100%;border:1px solid #ddd;margin:.5em 0}")


def format_value(value: Any, digits: int = 3, missing: str = "–") -> str:
    """A value as a document shows it: floats to ``digits`` decimals, ``None`` as ``missing``."""
    if value is None:
        return missing
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown(blocks: Sequence[Block]) -> str:
    lines: list[str] = []
    for block in blocks:
        if isinstance(block, Heading):
            lines.append(f"{'#' * block.level} {block.text}")
        elif isinstance(block, Paragraph):
            lines.append(block.text)
        elif isinstance(block, Bullets):
            lines += ["- " + item.replace("\n", "\n  ") for item in block.items]
        elif isinstance(block, Table):
            lines += [_markdown_row(block.header), "|" + "---|" * len(block.header)]
            lines += [_markdown_row(row) for row in block.rows]
        elif isinstance(block, Figure):
            if not block.file:
                raise ValueError(f"figure {block.alt!r} has no file for the Markdown to link")
            lines.append(f"![{block.alt}]({block.file})")
        lines.append("")
    return "\n".join(lines)


def html(blocks: Sequence[Block], title: str) -> str:
    """A self-contained HTML page (figures embedded)."""
    body: list[str] = []
    for block in blocks:
        if isinstance(block, Heading):
            body.append(f"<h{block.level}>{_inline(block.text)}</h{block.level}>")
        elif isinstance(block, Paragraph):
            body.append(f"<p>{_inline(block.text)}</p>")
        elif isinstance(block, Bullets):
            body.append("<ul>" + "".join(f"<li>{_inline(item)}</li>" for item in block.items) + "</ul>")
        elif isinstance(block, Table):
            head = "".join(f"<th>{_inline(h)}</th>" for h in block.header)
            rows = "".join("<tr>" + "".join(f"<td>{_inline(v)}</td>" for v in row) + "</tr>" for row in block.rows)
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif isinstance(block, Figure):
            src = "data:image/png;base64," + base64.b64encode(block.png).decode()
            caption = f"<figcaption>{_inline(block.caption)}</figcaption>" if block.caption else ""
            body.append(f'<figure><img alt="{_html.escape(block.alt)}" src="{src}">{caption}</figure>')
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{_html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>\n")


def _markdown_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |"


_CODE = re.compile(r"`([^`]+)`")


def _inline(text: str) -> str:
    return _CODE.sub(r"<code>\1</code>", _html.escape(str(text)))
