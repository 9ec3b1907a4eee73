"""A small document model rendered both as Markdown and as self-contained HTML.

The report is built once as a list of blocks (headings, paragraphs, bullet lists,
code, tables, images) and written twice: ``report.md`` (images linked as files) and
``report.html`` (images embedded as base64, so the file stands alone). Inline markup is
the two kinds the report uses: ``**bold**`` and ```code```.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from typing import Sequence

__all__ = ["Document", "table_width_px"]

#: Page width the tables must fit, px (the HTML body is this wide at most).
PAGE_WIDTH_PX = 1200
#: Approximate width of one character of table text (sans-serif 14 px), px, and the
#: padding and border of one cell, px: used to check that a table fits the page.
CHAR_PX = 7.5
CELL_PAD_PX = 14


def table_width_px(header: Sequence[str], rows: Sequence[Sequence[str]], wrap: Sequence[int] = (),
                   wrap_chars: int = 24) -> float:
    """Estimated rendered width of a table, px.

    A header wraps between words; a body cell does not, except in the columns listed
    in ``wrap`` (long text), which wrap at about ``wrap_chars`` characters (never
    narrower than their longest word).
    """
    def text(c: str) -> str:
        return c.replace("**", "").replace("`", "")

    def longest_word(c: str) -> int:
        return max((len(w) for w in text(c).split()), default=0)

    width = 0.0
    for j in range(len(header)):
        body = [r[j] for r in rows if j < len(r)]
        need = longest_word(header[j])
        for c in body:
            n = len(text(c))
            need = max(need, max(min(n, wrap_chars), longest_word(c)) if j in wrap else n)
        width += need * CHAR_PX + CELL_PAD_PX
    return width


def _inline_html(text: str) -> str:
    t = html.escape(text)
    parts = t.split("**")
    t = "".join(f"<b>{x}</b>" if i % 2 else x for i, x in enumerate(parts))
    parts = t.split("`")
    return "".join(f"<code>{x}</code>" if i % 2 else x for i, x in enumerate(parts))


def _md_cell(text: str) -> str:
    return text.replace("|", "/").replace("\n", " ")


_CSS = (
    f"body{{font-family:sans-serif;max-width:{PAGE_WIDTH_PX}px;margin:auto;padding:1em;line-height:1.4}}"
    "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:2px 6px;"
    "text-align:right;vertical-align:top}td:first-child,th:first-child{text-align:left}"
    "td.w{text-align:left;max-width:36em;overflow-wrap:anywhere}th{background:#eee}"
    "pre{background:#f4f4f4;padding:.5em;white-space:pre-wrap;overflow-wrap:anywhere}"
    "img{max-width:100%}figcaption{font-style:italic}"
)


@dataclass
class Document:
    """Report blocks, rendered both as Markdown (:meth:`markdown`) and HTML (:meth:`html`)."""

    blocks: list = field(default_factory=list)

    def h(self, level: int, text: str) -> None:
        """A heading (level 1-4)."""
        self.blocks.append(("h", level, text))

    def p(self, text: str) -> None:
        """A paragraph."""
        self.blocks.append(("p", text))

    def bullets(self, items: Sequence[str]) -> None:
        """A bullet list (nothing when empty)."""
        items = [x for x in items if x]
        if items:
            self.blocks.append(("ul", items))

    def code(self, text: str) -> None:
        """A preformatted block (wraps in HTML)."""
        self.blocks.append(("code", text))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[str]], wrap: Sequence[int] = ()) -> None:
        """A table; columns in ``wrap`` hold long text (left-aligned, wrapped in HTML).

        Raises
        ------
        ValueError
            The table would not fit :data:`PAGE_WIDTH_PX` (split it).
        """
        width = table_width_px(header, rows, wrap)
        if width > PAGE_WIDTH_PX:
            raise ValueError(f"table {list(header)} is about {width:.0f} px wide, more than {PAGE_WIDTH_PX} px")
        self.blocks.append(("table", list(header), [list(r) for r in rows], tuple(wrap)))

    def image(self, name: str, png: bytes, caption: str) -> None:
        """A figure: ``name`` is its file next to ``report.md``."""
        self.blocks.append(("img", name, png, caption))

    def markdown(self) -> str:
        """The document as Markdown."""
        out = []
        for b in self.blocks:
            if b[0] == "h":
                out.append("#" * b[1] + " " + b[2])
            elif b[0] == "p":
                out.append(b[1])
            elif b[0] == "ul":
                out.append("\n".join(f"- {x}" for x in b[1]))
            elif b[0] == "code":
                out.append("```\n" + b[1] + "\n```")
            elif b[0] == "table":
                lines = ["| " + " | ".join(_md_cell(x) for x in b[1]) + " |", "|" + "|".join("---" for _ in b[1]) + "|"]
                lines += ["| " + " | ".join(_md_cell(x) for x in r) + " |" for r in b[2]]
                out.append("\n".join(lines))
            elif b[0] == "img":
                out.append(f"![{b[3]}]({b[1]})\n\n*{b[3]}*")
        return "\n\n".join(out) + "\n"

    def html(self, title: str) -> str:
        """The document as one self-contained HTML page (figures embedded)."""
        out = [
            "<!DOCTYPE html>", "<html><head><meta charset='utf-8'>",
            "<meta name='viewport' content='width=device-width, initial-scale=1'>",
            f"<title>{html.escape(title)}</title>", f"<style>{_CSS}</style>", "</head><body>",
        ]
        for b in self.blocks:
            if b[0] == "h":
                out.append(f"<h{b[1]}>{_inline_html(b[2])}</h{b[1]}>")
            elif b[0] == "p":
                out.append(f"<p>{_inline_html(b[1])}</p>")
            elif b[0] == "ul":
                out.append("<ul>" + "".join(f"<li>{_inline_html(x)}</li>" for x in b[1]) + "</ul>")
            elif b[0] == "code":
                out.append(f"<pre>{html.escape(b[1])}</pre>")
            elif b[0] == "table":
                wrap = b[3]
                out.append("<table><tr>" + "".join(f"<th>{_inline_html(x)}</th>" for x in b[1]) + "</tr>")
                out += ["<tr>" + "".join(("<td class='w'>" if j in wrap else "<td>") + f"{_inline_html(x)}</td>"
                                         for j, x in enumerate(r)) + "</tr>" for r in b[2]]
                out.append("</table>")
            elif b[0] == "img":
                data = base64.b64encode(b[2]).decode("ascii")
                out.append(f"<figure><img alt='{html.escape(b[3])}' src='data:image/png;base64,{data}'>"
                           f"<figcaption>{_inline_html(b[3])}</figcaption></figure>")
        out.append("</body></html>")
        return "\n".join(out) + "\n"
