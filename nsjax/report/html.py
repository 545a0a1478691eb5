"""The pieces every report page is made of: escaping, tables, images, the page shell, reading the inputs.

A page is one self-contained HTML file with its images in folders beside it:
relative links only, no network, no JavaScript framework (a few lines of
plain JS sort the tables), so it opens from the file system and can be
copied or archived as one folder. Every string from the inputs goes through
`esc` before it reaches the page: scene tokens, rule names and decision
labels are data, never markup.
"""

from __future__ import annotations

import html
import math
import pathlib
import re
import urllib.parse
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from nsjax import io
from nsjax.errors import UserError


class ReportInputError(UserError, ValueError):
    """An input of a report (a metrics.json, an image folder) lacks what the page shows; names the file and field."""


def esc(value) -> str:
    """`value` as text safe inside an element or a quoted attribute."""
    return html.escape(str(value), quote=True)


def href(relative: str | pathlib.PurePath) -> str:
    """A relative link to a file beside the page: '/'-separated, each part percent-encoded (tokens may hold
    any character), attribute-escaped."""
    parts = pathlib.PurePath(relative).parts
    return esc("/".join(urllib.parse.quote(p) for p in parts))


def anchor(name: str) -> str:
    """An element id made of `name`: only letters, digits, '-' and '_' (a token stays recognisable)."""
    return "id-" + re.sub(r"[^A-Za-z0-9_-]", "_", str(name))


def fmt(value, digits: int = 3) -> str:
    """A number as the tables show it; None or NaN as 'n/a' (a sub-score without a map, a step not evaluated)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def require(mapping, key: str, where: str):
    """`mapping[key]`, or ReportInputError naming `where` (the file, and the path to `mapping` in it) and `key`."""
    if not isinstance(mapping, dict):
        raise ReportInputError(f"{where}: expected an object, found {type(mapping).__name__}")
    if key not in mapping:
        raise ReportInputError(f"{where}: field {key!r} missing")
    return mapping[key]


def read_json(path: pathlib.Path):
    """The JSON object in `path`; ReportInputError naming the file when it is absent or not JSON."""
    try:
        return io.loads_json(pathlib.Path(path).read_text())
    except FileNotFoundError:
        raise ReportInputError(f"{path}: file missing") from None
    except ValueError as e:
        raise ReportInputError(f"{path}: not valid JSON ({e})") from None


@dataclass(frozen=True)
class Cell:
    """One table cell: its inner HTML (already escaped), the key the column sorts by, a CSS class, a tooltip."""

    html: str
    sort: str | float | None = None
    css: str | None = None
    title: str | None = None


def text(value, *, sort=None, css: str | None = None, title: str | None = None) -> Cell:
    """A cell showing `value` as escaped text (left-aligned; numbers stay right-aligned)."""
    return Cell(esc(value), sort, "t" if not css else f"t {css}", title)


def number(value, digits: int = 3, *, css: str | None = None, title: str | None = None) -> Cell:
    """A cell showing a number, sorting by it (None and NaN sort first)."""
    sort = -math.inf if value is None or (isinstance(value, float) and math.isnan(value)) else float(value)
    return Cell(esc(fmt(value, digits)), sort, css, title)


def table(
    headers: Sequence[str],
    rows: Iterable[Sequence[Cell]],
    *,
    table_id: str,
    sortable: bool = True,
    caption: str | None = None,
) -> str:
    """An HTML table; with `sortable` a click on a header sorts the rows by that column (`SORT_JS`)."""
    out = [f'<table id="{esc(table_id)}"{" class=sortable" if sortable else ""}>']
    if caption:
        out.append(f"<caption>{esc(caption)}</caption>")
    out.append("<thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in headers) + "</tr></thead><tbody>")
    for row in rows:
        cells = []
        for c in row:
            attrs = ""
            if c.sort is not None:
                attrs += f' data-sort="{esc(c.sort)}"'
            if c.css:
                attrs += f' class="{esc(c.css)}"'
            if c.title:
                attrs += f' title="{esc(c.title)}"'
            cells.append(f"<td{attrs}>{c.html}</td>")
        out.append("<tr>" + "".join(cells) + "</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def image(src: str | pathlib.PurePath, alt: str, *, width: int | None = None, css: str | None = None) -> str:
    """An <img> of a file beside the page."""
    w = f' width="{int(width)}"' if width else ""
    c = f' class="{esc(css)}"' if css else ""
    return f'<img src="{href(src)}" alt="{esc(alt)}"{w}{c}>'


def link(target: str | pathlib.PurePath, inner_html: str) -> str:
    """<a> to a file beside the page (or '#anchor'); `inner_html` is already escaped."""
    target = str(target)
    return f'<a href="{esc(target) if target.startswith("#") else href(target)}">{inner_html}</a>'


def definitions(items: Iterable[tuple[str, object]]) -> str:
    """A <dl> of settings: names and values, both escaped."""
    return "<dl>" + "".join(f"<dt>{esc(k)}</dt><dd>{esc(fmt(v))}</dd>" for k, v in items) + "</dl>"


CSS = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em; color: #222; max-width: 1400px; }
h1 { font-size: 1.5em; } h2 { margin-top: 1.6em; border-bottom: 1px solid #ccc; } h3 { margin-bottom: 0.3em; }
table { border-collapse: collapse; margin: 0.6em 0; }
th, td { border: 1px solid #ccc; padding: 2px 7px; text-align: right; }
th { background: #f0f0f0; text-align: center; } td:first-child, th:first-child { text-align: left; }
table.sortable th { cursor: pointer; } table.sortable th:hover { background: #e0e0ff; }
caption { text-align: left; font-weight: bold; padding: 2px 0; }
td.t { text-align: left; } td.fail { background: #f8c8c8; font-weight: bold; }
tr.this td { font-weight: bold; }
dl { display: grid; grid-template-columns: max-content auto; gap: 1px 12px; }
dt { font-weight: bold; } dd { margin: 0; }
.scene { display: flex; gap: 16px; flex-wrap: wrap; align-items: flex-start; }
.timeline { display: flex; flex-wrap: wrap; gap: 1px; font: 11px monospace; margin: 4px 0; max-width: 900px; }
.step { width: 13px; height: 22px; position: relative; border-radius: 2px; }
.step.event { outline: 3px solid #d00; z-index: 1; }
.legend span { display: inline-block; padding: 1px 6px; margin: 1px 3px 1px 0; border-radius: 2px; font-size: 12px; }
.thumbs { display: flex; flex-wrap: wrap; gap: 10px; } .thumbs figure { margin: 0; font-size: 12px; width: 240px; }
.note { color: #555; font-size: 12px; }
"""

# Sorts a table by the clicked column: numbers by value (data-sort), the rest as text; a second click reverses.
SORT_JS = """
document.querySelectorAll("table.sortable").forEach(function (t) {
  t.querySelectorAll("th").forEach(function (th, col) {
    th.addEventListener("click", function () {
      var body = t.tBodies[0], rows = Array.from(body.rows), dir = th.dataset.dir === "asc" ? -1 : 1;
      th.dataset.dir = dir === 1 ? "asc" : "desc";
      function key(r) { var c = r.cells[col], v = c.dataset.sort !== undefined ? c.dataset.sort : c.textContent;
                        var n = parseFloat(v); return isNaN(n) ? v : n; }
      rows.sort(function (a, b) { var x = key(a), y = key(b); return (x > y ? 1 : x < y ? -1 : 0) * dir; });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
"""


def page(title: str, body: str) -> str:
    """The whole HTML document: `body` (already escaped HTML) in the shared style, with the table sorter."""
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">\n<title>{esc(title)}</title>\n'
        f'<meta name="viewport" content="width=device-width, initial-scale=1">\n<style>{CSS}</style></head>\n'
        f"<body>\n<h1>{esc(title)}</h1>\n{body}\n<script>{SORT_JS}</script>\n</body></html>\n"
    )


def write_page(path, document: str) -> pathlib.Path:
    """Writes the page atomically: a browser reloading it sees the old page or the new one, never half."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return io.write_text(path, document)
