"""Text shown to people: untrusted text made inert, and the kit's self-contained HTML page.

The report (report.py) and grading (grade.py) both show text that came from outside: model
output, a student's file name, a plugin planner's name. `visible` shows control and bidirectional
characters as escapes and line breaks as spaces, so no cell breaks or reorders a line; `md` also
escapes HTML and Markdown syntax for a Markdown table cell, `html_text` HTML syntax for a page.
`html_page` wraps a body in one page with the kit's inline CSS and no external resources.
"""
from __future__ import annotations

import html
import re
from typing import Any

_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f\u061c\u200b-\u200f\u2028-\u202e\u2066-\u2069\ufeff]")

CSS = """body{font-family:sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:13px}
th,td{border:1px solid #bbb;padding:3px 7px;text-align:left}th{background:#eef}td.n,th.n{text-align:right}
.note{color:#555;font-size:13px;max-width:900px}figure{margin:1em 0}figcaption{font-size:13px;color:#444}"""


def visible(text: Any, limit: int | None = 300) -> str:
    """Untrusted text made inert for a terminal or a page: control and bidi characters shown as
    escapes, line breaks as spaces, cut to `limit` characters (None: not cut)."""
    text = str(text).replace("\r\n", " ").replace("\n", " ").replace("\t", " ")
    text = _CONTROL.sub(lambda m: f"\\u{ord(m.group()):04x}", text)
    return text if limit is None or len(text) <= limit else text[:limit - 1] + "…"


def md(text: Any, limit: int = 300) -> str:
    """Untrusted text for a Markdown table cell: HTML and Markdown syntax escaped."""
    text = html.escape(visible(text, limit), quote=False)
    return re.sub(r"([\\`*_\[\]|#!~])", r"\\\1", text)


def plain(text: Any, limit: int = 300) -> str:
    """Untrusted text for a Markdown table printed to a terminal: `visible`, with only `|` escaped."""
    return visible(text, limit).replace("|", "\\|")


def html_text(text: Any, limit: int | None = 300) -> str:
    """Untrusted text for an HTML page (element text or a quoted attribute): `visible`, then escaped."""
    return html.escape(visible(text, limit))


def html_page(title: str, body: str, css: str = "") -> str:
    """A self-contained HTML page in the kit's style (inline CSS, plus a page's own `css`; no external
    resources)."""
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}'
            f"</title>\n<style>{CSS}{css}</style></head>\n<body>\n<h1>{html.escape(title)}</h1>\n{body}\n"
            f"</body></html>\n")
