"""A page written as Markdown and HTML at once (:class:`Page`): headings, paragraphs, tables,
images and code, with every user-supplied text escaped for both."""

from __future__ import annotations

import base64
import html
import re
from pathlib import Path
from typing import Any

import numpy as np


class Page:
    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self.md: list[str] = []
        self.html: list[str] = []

    @property
    def figures(self) -> Path:
        """The folder of the report's figures (``best/`` holds the best robots')."""
        return self.out_dir / "figures"

    def heading(self, level: int, text: str, anchor: str = "") -> None:
        self.md += [f"{'#' * level} {_md(text)}", ""]
        ident = f' id="{anchor}"' if anchor else ""
        self.html.append(f"<h{level}{ident}>{html.escape(text)}</h{level}>")

    def paragraph(self, text: str) -> None:
        self.md += [_md(text), ""]
        self.html.append(f"<p>{html.escape(text)}</p>")

    def bullets(self, items: list[str]) -> None:
        self.md += [*(f"- {_md(item)}" for item in items), ""]
        self.html.append("<ul>" + "".join(f"<li>{html.escape(i)}</li>" for i in items) + "</ul>")

    def pre(self, text: str) -> None:
        fence = _fence_for(text)
        self.md += [fence, text.rstrip(), fence, ""]
        self.html.append(f"<pre>{html.escape(text.rstrip())}</pre>")

    def table(self, header: list[str], rows: list[list[str]], row_classes: list[str] | None = None) -> None:
        self.md.append("| " + " | ".join(_md(h) for h in header) + " |")
        self.md.append("|" + "|".join("---" for _ in header) + "|")
        self.md += ["| " + " | ".join(_md(cell) for cell in row) + " |" for row in rows]
        self.md.append("")
        classes = row_classes or [""] * len(rows)
        head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
        body = "".join(
            (f'<tr class="{cls}">' if cls else "<tr>")
            + "".join(f"<td{_NUM if _is_number(c) else ''}>{html.escape(c)}</td>" for c in row)
            + "</tr>"
            for row, cls in zip(rows, classes, strict=True)
        )
        self.html.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")

    def image(self, path: Path, caption: str, *, width: str = "100%") -> None:
        """An image file inside the report folder: linked from Markdown, embedded in HTML."""
        relative = path.relative_to(self.out_dir).as_posix()
        self.md += [f"![{_md(caption)}]({relative})", "", f"*{_md(caption)}*", ""]
        mime = {".png": "image/png", ".gif": "image/gif", ".svg": "image/svg+xml"}[path.suffix]
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        self.html.append(
            f'<figure><img style="max-width:{width}" alt="{html.escape(caption)}" '
            f'src="data:{mime};base64,{data}"><figcaption>{html.escape(caption)}</figcaption></figure>'
        )


# Every character that can start Markdown syntax or inline HTML; CommonMark lets a backslash escape
# any ASCII punctuation, so escaped text renders as itself. An underscore inside a word (log2_flops)
# never starts emphasis and stays as it is, so the Markdown source stays readable.
_MARKDOWN_SPECIAL = re.compile(r"([\\`*\[\]<>|~#&!]|(?<![A-Za-z0-9])_|_(?![A-Za-z0-9]))")


def _md(text: str) -> str:
    """``text`` as literal Markdown inline text: no markup, no HTML, and on one line."""
    return _MARKDOWN_SPECIAL.sub(r"\\\1", " ".join(text.splitlines()))


def _fence_for(text: str) -> str:
    """A code fence longer than any run of backticks in ``text``, so that nothing in it closes it."""
    longest = max((len(run) for run in re.findall(r"`+", text)), default=0)
    return "`" * max(3, longest + 1)


_NUM = ' class="num"'


_NUMBER = re.compile(r"^(-|[-+<]?[\d.]+(e[-+]?\d+)?|\[[-\d.e+, ]+\]|[-+]?[\d.]+(e[-+]?\d+)? \[\d+\])$")


def _is_number(cell: str) -> bool:
    """Whether a table cell is a number (or a CI, or "x [n]"), to be right-aligned."""
    return bool(_NUMBER.match(cell))


CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif; max-width: 1180px;
       margin: 2em auto; padding: 0 1em; color: #1a1a1a; line-height: 1.45; }
h1 { border-bottom: 2px solid #333; padding-bottom: .2em; }
h2 { border-bottom: 1px solid #bbb; padding-bottom: .15em; margin-top: 2em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .92em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; text-align: left; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
thead { background: #f0f0f0; }
tr.paper td { color: #666; font-style: italic; background: #fafafa; }
pre { background: #f6f6f6; padding: .8em; overflow-x: auto; font-size: .85em; }
figure { margin: 1em 0; }
figure img { height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: .9em; }
.warn { color: #8a4b00; }
"""


def format_cell(value: Any) -> str:
    if isinstance(value, float | np.floating):
        return f"{value:.4g}"
    return str(value)
