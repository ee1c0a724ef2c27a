"""Small HTML builders for the run report: escaped text, tables, sections and the page shell.

Everything is escaped here, at the edge (``esc``); callers pass plain strings and numbers, and
``Markup`` for fragments these helpers built. The page has inline CSS, no scripts and no
resource outside the run folder.
"""

from __future__ import annotations

import html
import math
import numbers
from collections.abc import Iterable, Sequence


class Markup(str):
    """A string that is already HTML (built by this module); ``esc`` leaves it as it is, and
    ``+`` with a plain string escapes the plain one."""

    def __add__(self, other) -> "Markup":
        return Markup(str.__add__(self, esc(other)))

    def __radd__(self, other) -> "Markup":
        return Markup(str.__add__(esc(other), self))


def esc(value) -> Markup:
    """``value`` as HTML text (Markup passes through, None is an empty string)."""
    if isinstance(value, Markup):
        return value
    return Markup("" if value is None else html.escape(str(value), quote=True))


def join(parts: Iterable) -> Markup:
    return Markup("".join(esc(p) for p in parts))


def number(value, digits: int = 4) -> str:
    """Numbers for tables: ints as they are, floats to ``digits`` significant digits."""
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, numbers.Integral):
        return f"{int(value):,}"
    if isinstance(value, numbers.Real):
        value = float(value)
        if not math.isfinite(value):
            return str(value)
        return f"{value:.{digits}g}" if abs(value) < 10 ** digits else f"{value:,.0f}"
    return str(value)


def duration(seconds: float | None) -> str:
    """``1h02m03s`` / ``2m05s`` / ``4.2s``; "-" for None."""
    if seconds is None:
        return "-"
    if seconds < 60:
        return f"{seconds:.1f}s"
    whole = int(round(seconds))
    if whole >= 3600:
        return f"{whole // 3600}h{whole % 3600 // 60:02d}m{whole % 60:02d}s"
    return f"{whole // 60}m{whole % 60:02d}s"


def size(num_bytes: int | None) -> str:
    """Bytes in B / KiB / MiB / GiB / TiB."""
    if num_bytes is None:
        return "-"
    value, unit = float(num_bytes), "B"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if value < 1024 or unit == "TiB":
            break
        value /= 1024
    return f"{int(value)} B" if unit == "B" else f"{value:.1f} {unit}"


def table(headers: Sequence[str] | None, rows: Iterable[Sequence],
          numeric_from: int = 1) -> Markup:
    """A table (no header row when ``headers`` is None); columns from ``numeric_from`` on are
    right-aligned (class ``num``); numbers (and None) in cells are formatted by ``number``."""
    def cell(tag: str, i: int, value) -> Markup:
        attr = ' class="num"' if i >= numeric_from else ""
        text = number(value) if value is None or isinstance(value, numbers.Real) else value
        return Markup(f"<{tag}{attr}>") + esc(text) + Markup(f"</{tag}>")

    head = "" if headers is None else \
        f"<thead><tr>{join(cell('th', i, h) for i, h in enumerate(headers))}</tr></thead>"
    body = join(Markup("<tr>") + join(cell("td", i, c) for i, c in enumerate(row)) + Markup("</tr>")
                for row in rows)
    return Markup(f"<table>{head}<tbody>{body}</tbody></table>")


def para(*parts, cls: str | None = None) -> Markup:
    attr = f' class="{cls}"' if cls else ""
    return Markup(f"<p{attr}>") + join(parts) + Markup("</p>")


def missing(text: str) -> Markup:
    """The one line a section shows when its input is missing or unreadable."""
    return para(text, cls="missing")


def image(src: str, alt: str, link: str | None = None) -> Markup:
    """An image at ``src`` (relative to the page), linked to ``link`` when given."""
    tag = Markup(f'<img src="{esc(src)}" alt="{esc(alt)}">')
    if link:
        tag = Markup(f'<a href="{esc(link)}">') + tag + Markup("</a>")
    return Markup('<figure>') + tag + Markup("</figure>")


def details(summary: str, body: Markup) -> Markup:
    return Markup("<details><summary>") + esc(summary) + Markup("</summary>") + body \
        + Markup("</details>")


def pre(text: str) -> Markup:
    return Markup("<pre>") + esc(text) + Markup("</pre>")


def section(anchor: str, title: str, body: Markup) -> Markup:
    return Markup(f'<section id="{esc(anchor)}"><h2>{esc(title)}</h2>') + body \
        + Markup("</section>")


_CSS = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 0 auto; max-width: 1200px; padding: 1em 2em;
       color: #222; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; }
h2 { font-size: 1.2em; border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.6em; }
nav a { margin-right: 0.9em; }
table { border-collapse: collapse; margin: 0.5em 0; }
th, td { border: 1px solid #ddd; padding: 0.2em 0.6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
td.num, th.num { text-align: right; font-variant-numeric: tabular-nums; }
p.missing { color: #8a6d3b; background: #fcf8e3; padding: 0.3em 0.6em; border-radius: 3px; }
figure { margin: 0.5em 0; }
img { max-width: 100%; height: auto; border: 1px solid #eee; }
pre { background: #f7f7f7; padding: 0.6em; overflow: auto; max-height: 40em; }
.grid { display: flex; flex-wrap: wrap; gap: 1em; }
"""


def page(title: str, header: Markup, sections: Sequence[tuple[str, str, Markup]]) -> str:
    """The whole document: ``header`` then ``(anchor, title, body)`` sections with a table of
    contents."""
    nav = join(Markup(f'<a href="#{esc(a)}">') + esc(t) + Markup("</a>") for a, t, _ in sections)
    body = join(section(a, t, b) for a, t, b in sections)
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>"
            f"{header}<nav>{nav}</nav>{body}</body></html>\n")
