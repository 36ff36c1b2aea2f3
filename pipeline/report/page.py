"""The report's page model (sections holding plots, tables and data files) and its HTML.

A :class:`Section` knows the files it contributes (``<section id>-<name>.png|csv``); the page
is one self-contained HTML file (inline CSS, no scripts, no external resources) with a table of
contents, each section's plots with captions and links to the numbers behind them, and its
tables. Rendering is a pure function of the sections, so the same numbers give the same bytes.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import polars as pl

MAX_TABLE_ROWS = 50  # longer tables show their first rows; the CSV holds all


@dataclass(frozen=True)
class Table:
    """A table shown on the page (first MAX_TABLE_ROWS rows) and written whole as CSV."""

    name: str
    caption: str
    df: pl.DataFrame


@dataclass(frozen=True)
class Data:
    """Numbers behind a plot that are not shown as a table (too long to read), written as CSV."""

    name: str
    df: pl.DataFrame


@dataclass(frozen=True)
class Plot:
    """A PNG with its caption; ``data`` names the section's tables / data files it is drawn from."""

    name: str
    png: bytes
    caption: str
    alt: str
    data: tuple[str, ...] = ()


@dataclass(frozen=True)
class Section:
    """One report section; ``missing`` lists inputs not in the build (shown with the reason the
    page is given for each); ``notes``: sentences shown where a plot would be when there is
    nothing to draw, and other warnings (a dataset without train episodes)."""

    id: str
    title: str
    intro: str
    plots: tuple[Plot, ...] = ()
    tables: tuple[Table, ...] = ()
    data: tuple[Data, ...] = ()
    summary: dict = field(default_factory=dict)
    missing: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        names = [x.name for x in self.plots + self.tables + self.data]
        if len(names) != len(set(names)):
            raise ValueError(f"section {self.id!r}: plot, table and data names must be unique, got {names}")

    def file_of(self, name: str) -> str:
        """The file name of the section's table, data file or plot called ``name``."""
        if any(x.name == name for x in self.tables + self.data):
            return f"{self.id}-{name}.csv"
        if any(p.name == name for p in self.plots):
            return f"{self.id}-{name}.png"
        raise KeyError(f"section {self.id!r} has nothing called {name!r}")

    def files(self) -> dict[str, bytes]:
        """Every file this section contributes, by file name."""
        out = {self.file_of(p.name): p.png for p in self.plots}
        out.update({self.file_of(t.name): csv_bytes(t.df) for t in self.tables + self.data})
        return out


def absent(section_id: str, title: str, intro: str, missing: Sequence[str]) -> Section:
    """A section whose inputs are not in this build."""
    return Section(
        section_id, title, intro, missing=tuple(missing), summary={"present": False, "missing": list(missing)}
    )


def csv_bytes(df: pl.DataFrame) -> bytes:
    return df.write_csv().encode()


def format_cell(column: str, value) -> str:
    """A cell for display: shares and rates as percentages, large numbers grouped, 4 significant digits."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return f"{value:,}"
    if isinstance(value, float):
        if column.endswith(("_share", "_rate")):
            return f"{100 * value:.1f} %"
        return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.4g}"
    return html.escape(str(value))


def header_html(column: str) -> str:
    """A column name that may wrap after its underscores (so wide tables fit a laptop screen)."""
    return "_<wbr>".join(html.escape(part) for part in column.split("_"))


def table_html(table: Table, href: str) -> str:
    """The table (its first MAX_TABLE_ROWS rows) with caption and CSV link; no rows: a line saying so."""
    df = table.df
    if df.height == 0:
        return f'<p class="data">{html.escape(table.caption)} No rows. <a href="{href}">{href}</a></p>'
    head = "".join(f"<th>{header_html(c)}</th>" for c in df.columns)
    body = "\n".join(
        "<tr>"
        + "".join(
            f'<td class="{"num" if isinstance(v, (int, float)) and not isinstance(v, bool) else "txt"}">'
            f"{format_cell(c, v)}</td>"
            for c, v in zip(df.columns, row)
        )
        + "</tr>"
        for row in df.head(MAX_TABLE_ROWS).iter_rows()
    )
    more = f" Showing {MAX_TABLE_ROWS} of {df.height} rows." if df.height > MAX_TABLE_ROWS else ""
    # a figure, not <caption>: a caption is only as wide as its table, and these tables can be narrow
    return (
        f'<figure class="table">\n<figcaption>{html.escape(table.caption)}{more} '
        f'<a href="{href}">{href}</a></figcaption>\n<div class="scroll"><table>\n'
        f"<thead><tr>{head}</tr></thead>\n<tbody>\n{body}\n</tbody>\n</table></div>\n</figure>"
    )


def plot_html(section: Section, plot: Plot) -> str:
    links = ", ".join(f'<a href="{f}">{f}</a>' for f in (section.file_of(n) for n in plot.data))
    data = f' <span class="data">Data: {links}.</span>' if links else ""
    src = section.file_of(plot.name)
    return (
        f'<figure>\n<img src="{src}" alt="{html.escape(plot.alt)}">\n'
        f"<figcaption>{html.escape(plot.caption)}{data}</figcaption>\n</figure>"
    )


def _missing_html(missing: Sequence[str], reasons: Mapping[str, str]) -> str:
    items = "".join(
        f"<li><code>{html.escape(m)}</code>" + (f": {html.escape(reasons[m])}" if reasons.get(m) else "") + "</li>"
        for m in missing
    )
    return f'<div class="absent">Not in this build:<ul>{items}</ul></div>'


def section_html(number: int, section: Section, reasons: Mapping[str, str] | None = None) -> str:
    parts = [
        f'<section id="{section.id}">',
        f"<h2>{number}. {html.escape(section.title)}</h2>",
        f"<p>{html.escape(section.intro)}</p>",
    ]
    if section.missing:
        parts.append(_missing_html(section.missing, reasons or {}))
    parts += [f'<p class="note">{html.escape(n)}</p>' for n in section.notes]
    parts += [plot_html(section, p) for p in section.plots]
    parts += [table_html(t, section.file_of(t.name)) for t in section.tables]
    extra = [d for d in section.data if not any(d.name in p.data for p in section.plots)]
    if extra:
        parts.append(
            '<p class="data">More data: '
            + ", ".join(f'<a href="{section.file_of(d.name)}">{section.file_of(d.name)}</a>' for d in extra)
            + ".</p>"
        )
    parts.append("</section>")
    return "\n".join(parts)


CSS = """
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #222; margin: 0 auto;
       max-width: 1120px; padding: 1.5em; overflow-wrap: anywhere; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { font-size: 1.25em; border-bottom: 1px solid #ddd; padding-bottom: 0.2em; margin-top: 2em; }
.meta { color: #666; margin-top: 0; }
nav ol { columns: 2; }
figure { margin: 1em 0; }
figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.92em; }
figure.table figcaption { padding-bottom: 0.3em; }
table { border-collapse: collapse; font-size: 0.9em; }
.scroll { overflow-x: auto; max-width: 100%; }
th, td { border-bottom: 1px solid #e6e6e6; padding: 0.2em 0.5em; }
th { background: #f6f6f6; text-align: left; vertical-align: bottom; overflow-wrap: normal; }
td { overflow-wrap: normal; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.absent, .note { background: #fff6e0; border-left: 3px solid #e0b050; padding: 0.4em 0.8em; }
.absent ul { margin: 0.2em 0; padding-left: 1.4em; }
.data { color: #555; }
code { font-size: 0.95em; }
"""


def render_page(
    title: str,
    meta: str,
    inputs: Mapping[str, bool],
    sections: Sequence[Section],
    reasons: Mapping[str, str] | None = None,
) -> str:
    """The whole page: header, inputs present, contents, then the sections in order; ``reasons``:
    why each missing input (of ``inputs`` and the sections' ``missing``) is not in the build."""
    reasons = reasons or {}
    toc = "\n".join(
        f'<li><a href="#{s.id}">{html.escape(s.title)}</a>'
        + (' <span class="meta">(not in this build)</span>' if s.missing and not s.plots else "")
        + "</li>"
        for s in sections
    )
    inputs_rows = "\n".join(
        f'<tr><td class="txt"><code>{html.escape(k)}</code></td>'
        f'<td class="txt">{"present" if v else "not in this build"}</td>'
        f'<td class="txt">{"" if v else html.escape(reasons.get(k, ""))}</td></tr>'
        for k, v in inputs.items()
    )
    body = "\n".join(section_html(i + 1, s, reasons) for i, s in enumerate(sections))
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{html.escape(title)}</title>
<style>{CSS}</style>
</head>
<body>
<header>
<h1>{html.escape(title)}</h1>
<p class="meta">{html.escape(meta)}</p>
</header>
<nav>
<h2>Contents</h2>
<ol>
{toc}
</ol>
</nav>
<figure class="table">
<figcaption>Inputs read from the build. <a href="summary.json">summary.json</a></figcaption>
<table>
<thead><tr><th>input</th><th>status</th><th>why not</th></tr></thead>
<tbody>
{inputs_rows}
</tbody>
</table>
</figure>
{body}
</body>
</html>
"""
