"""Self-contained HTML: one file, inline CSS, figures embedded as base64 PNG ``data:`` URIs.

No scripts, no external fonts, style sheets or images, so the report opens offline in any
browser and can be mailed or archived as it is. Helpers return HTML strings; every piece of
text that comes from data goes through ``esc``.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Iterable, Sequence

VERDICT_LABELS = {"pass": "PASS", "warn": "WARN", "fail": "FAIL", "info": "INFO"}

CSS = """
:root { --pass:#1a7f37; --warn:#b35900; --fail:#c62828; --info:#546e7a; --line:#d0d7de;
        --bg:#f6f8fa; --text:#1f2328; --muted:#57606a; }
* { box-sizing: border-box; }
body { font: 14px/1.45 -apple-system, "Segoe UI", "DejaVu Sans", Helvetica, Arial, sans-serif;
       color: var(--text); margin: 0; background: white; }
header { background: #0b3d5c; color: white; padding: 18px 32px; }
header h1 { margin: 0 0 4px; font-size: 22px; }
header .meta { color: #c9dbe6; font-size: 12.5px; }
header code { background: #174e70; color: white; }
main { padding: 8px 32px 48px; max-width: 1500px; }
nav { font-size: 13px; margin: 12px 0; color: var(--muted); }
nav a { margin-right: 12px; }
h2 { border-bottom: 2px solid var(--line); padding-bottom: 4px; margin-top: 36px; }
h3 { margin: 22px 0 8px; font-size: 15px; }
p.lead { color: var(--muted); margin: 4px 0 12px; max-width: 1100px; }
a { color: #0969da; text-decoration: none; } a:hover { text-decoration: underline; }
table { border-collapse: collapse; margin: 8px 0 16px; font-size: 13px; }
th, td { border: 1px solid var(--line); padding: 4px 8px; text-align: left; vertical-align: top; }
th { background: var(--bg); font-weight: 600; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
tr:target { background: #fff8c5; }
.badge { display: inline-block; min-width: 46px; text-align: center; padding: 1px 8px;
         border-radius: 10px; color: white; font-weight: 700; font-size: 12px; }
.badge.pass { background: var(--pass); } .badge.warn { background: var(--warn); }
.badge.fail { background: var(--fail); } .badge.info { background: var(--info); }
.verdict { font-size: 16px; margin: 18px 0 6px; }
.verdict .badge { font-size: 15px; padding: 3px 12px; }
figure { display: inline-block; margin: 6px 18px 14px 0; vertical-align: top; }
figure img { display: block; border: 1px solid var(--line); max-width: 100%; }
figcaption { color: var(--muted); font-size: 12.5px; max-width: 720px; margin-top: 4px; }
.gallery figure { max-width: 1460px; }
.flag { margin: 6px 0; padding: 6px 10px; border-left: 4px solid var(--warn); background: #fff8f0; }
.flag.fail { border-color: var(--fail); background: #fff3f3; }
.flag.info { border-color: var(--info); background: #f5f7f8; }
.flag .frames { font-size: 12.5px; color: var(--muted); }
.muted { color: var(--muted); }
details { margin: 8px 0; } details > summary { cursor: pointer; color: var(--muted); }
code { background: var(--bg); padding: 0 3px; border-radius: 3px; font-size: 12.5px; }
"""


def esc(text: object) -> str:
    return html.escape(str(text), quote=True)


def badge(verdict: str) -> str:
    return f'<span class="badge {esc(verdict)}">{VERDICT_LABELS.get(verdict, esc(verdict))}</span>'


def data_uri(image: bytes) -> str:
    """A ``data:`` URI of PNG or JPEG bytes (the type read from the signature)."""
    mime = "image/jpeg" if image.startswith(b"\xff\xd8") else "image/png"
    return f"data:{mime};base64," + base64.b64encode(image).decode("ascii")


def figure(image: bytes, caption: str, alt: str, anchor: str = "") -> str:
    """An embedded PNG or JPEG with its caption (``caption`` may hold HTML; ``alt`` is escaped)."""
    ident = f' id="{esc(anchor)}"' if anchor else ""
    return (f'<figure{ident}><img alt="{esc(alt)}" src="{data_uri(image)}">'
            f"<figcaption>{caption}</figcaption></figure>")


def table(header: Sequence[str], rows: Iterable[Sequence[object]], numeric: Sequence[bool] = (),
          row_ids: Sequence[str] | None = None, raw_html: bool = False) -> str:
    """A table; cells are escaped unless ``raw_html``; ``numeric[i]`` right-aligns column i."""
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = []
    for k, row in enumerate(rows):
        cells = []
        for i, cell in enumerate(row):
            cls = ' class="num"' if i < len(numeric) and numeric[i] else ""
            cells.append(f"<td{cls}>{cell if raw_html else esc(cell)}</td>")
        ident = f' id="{esc(row_ids[k])}"' if row_ids else ""
        body.append(f"<tr{ident}>{''.join(cells)}</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def section(anchor: str, title: str, lead: str, body: str) -> str:
    """A report section; ``lead`` says in one or two sentences what to look for."""
    return (f'<section id="{esc(anchor)}"><h2>{esc(title)}</h2>'
            f'<p class="lead">{lead}</p>{body}</section>')


def page(title: str, meta: str, nav: Sequence[tuple[str, str]], body: str) -> str:
    """The whole document: header, navigation (anchor, label) and the sections."""
    links = "".join(f'<a href="#{esc(a)}">{esc(label)}</a>' for a, label in nav)
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
        f"<title>{esc(title)}</title><style>{CSS}</style></head><body>"
        f"<header><h1>{esc(title)}</h1><div class=\"meta\">{meta}</div></header>"
        f"<main><nav>{links}</nav>{body}</main></body></html>\n"
    )


def fmt_ms(ns: float) -> str:
    """Nanoseconds -> ``'12.3 ms'`` (``'–'`` for NaN)."""
    if ns != ns:  # NaN
        return "–"
    return f"{ns * 1e-6:.1f} ms"


def fmt_pct(fraction: float) -> str:
    if fraction != fraction:
        return "–"
    return f"{100 * fraction:.1f} %"


def fmt_s(ns: float) -> str:
    """Nanoseconds -> ``'1.234 s'``."""
    if ns != ns:
        return "–"
    return f"{ns * 1e-9:.3f} s"


def fmt_num(value: float, digits: int = 0) -> str:
    if value != value:
        return "–"
    return f"{value:,.{digits}f}"


def fmt_bytes(size: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if size >= scale:
            return f"{size / scale:.1f} {unit}"
    return f"{size} B"


def link(anchor: str, text: str) -> str:
    return f'<a href="#{esc(anchor)}">{esc(text)}</a>'


def bullet_list(items: Iterable[str]) -> str:
    """A list of already-escaped HTML items."""
    return "<ul>" + "".join(f"<li>{item}</li>" for item in items) + "</ul>"
