"""Charts as inline SVG, drawn on the server (no JavaScript, nothing from a CDN).

``line_chart`` draws time series (each a polyline, breaking at missing values), an
optional estimate with its band (a shaded polygon between ``lo`` and ``hi``, the
estimate's points as circles) and optional horizontal limit lines. Every series is an
SVG group with ``data-signal`` and ``data-points`` (its number of drawn points), so a
test can read what the chart shows.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from html import escape

PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")
ESTIMATE = "#111111"


@dataclass
class Line:
    name: str
    t: Sequence[float]
    v: Sequence[float | None]


@dataclass
class Band:
    name: str
    t: Sequence[float]
    v: Sequence[float | None]
    lo: Sequence[float | None]
    hi: Sequence[float | None]


@dataclass
class Chart:
    title: str
    unit: str
    lines: list[Line] = field(default_factory=list)
    band: Band | None = None
    limits: list[tuple[str, float]] = field(default_factory=list)


def _finite(v: float | None) -> bool:
    return v is not None and math.isfinite(v)


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    span = hi - lo
    if span <= 0:
        return [lo]
    raw = span / n
    mag = 10 ** math.floor(math.log10(raw))
    step = min((s * mag for s in (1, 2, 2.5, 5, 10) if s * mag >= raw), default=raw)
    first = math.ceil(lo / step) * step
    out = []
    x = first
    while x <= hi + 1e-9 * span:
        out.append(round(x, 10))
        x += step
    return out


def _fmt(v: float) -> str:
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.1f}".rstrip("0").rstrip(".") if v != 0 else "0"


def line_chart(c: Chart, width: int = 720, height: int = 240) -> str:
    """The chart as an ``<svg>`` element (a string of markup, escaped)."""
    ml, mr, mt, mb = 52, 12, 24, 28
    pw, ph = width - ml - mr, height - mt - mb
    ts: list[float] = []
    vs: list[float] = []
    for ln in c.lines:
        for t, v in zip(ln.t, ln.v, strict=False):
            if _finite(v):
                ts.append(t)
                vs.append(float(v))  # type: ignore[arg-type]
    if c.band is not None:
        for seq in (c.band.v, c.band.lo, c.band.hi):
            for t, v in zip(c.band.t, seq, strict=False):
                if _finite(v):
                    ts.append(t)
                    vs.append(float(v))  # type: ignore[arg-type]
    for _, lim in c.limits:
        if vs and min(vs) - 0.5 * (max(vs) - min(vs) + 1) <= lim <= max(vs) + 0.5 * (max(vs) - min(vs) + 1):
            vs.append(lim)
    title = escape(f"{c.title} [{c.unit}]" if c.unit else c.title)
    head = (
        f'<svg class="chart" role="img" aria-label="{title}" viewBox="0 0 {width} {height}" '
        f'width="100%" preserveAspectRatio="xMidYMid meet" xmlns="http://www.w3.org/2000/svg">'
        f'<text x="{ml}" y="15" class="ctitle">{title}</text>'
    )
    if not ts:
        return (
            head + f'<text x="{width / 2}" y="{height / 2}" text-anchor="middle" class="empty">no data yet</text></svg>'
        )
    t0, t1 = min(ts), max(ts)
    if t1 <= t0:
        t1 = t0 + 1.0
    y0, y1 = min(vs), max(vs)
    pad = 0.05 * (y1 - y0) if y1 > y0 else max(abs(y0) * 0.05, 1.0)
    y0, y1 = y0 - pad, y1 + pad

    def px(t: float) -> float:
        return ml + (t - t0) / (t1 - t0) * pw

    def py(v: float) -> float:
        return mt + (y1 - v) / (y1 - y0) * ph

    out = [head, f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" class="plot"/>']
    for yt in _ticks(y0, y1):
        out.append(f'<line x1="{ml}" x2="{ml + pw}" y1="{py(yt):.1f}" y2="{py(yt):.1f}" class="grid"/>')
        out.append(f'<text x="{ml - 4}" y="{py(yt) + 4:.1f}" text-anchor="end" class="tick">{_fmt(yt)}</text>')
    hours = (t1 - t0) / 3600.0
    step_h = next((s for s in (1, 2, 3, 6, 12, 24, 48, 168) if hours / s <= 8), 336)
    tt = math.ceil(t0 / (step_h * 3600.0)) * step_h * 3600.0
    while tt <= t1:
        lab = dt.datetime.fromtimestamp(tt, dt.UTC).strftime("%H:%M" if step_h < 24 else "%d %b")
        out.append(f'<line x1="{px(tt):.1f}" x2="{px(tt):.1f}" y1="{mt}" y2="{mt + ph}" class="grid"/>')
        out.append(f'<text x="{px(tt):.1f}" y="{height - 10}" text-anchor="middle" class="tick">{lab}</text>')
        tt += step_h * 3600.0
    for name, lim in c.limits:
        if y0 <= lim <= y1:
            out.append(
                f'<g class="limit" data-limit="{escape(name)}"><line x1="{ml}" x2="{ml + pw}" y1="{py(lim):.1f}" '
                f'y2="{py(lim):.1f}"/><text x="{ml + pw - 2}" y="{py(lim) - 3:.1f}" text-anchor="end" class="tick">'
                f"{escape(name)} {_fmt(lim)}</text></g>"
            )
    b = c.band
    if b is not None:
        upper = [(px(t), py(h)) for t, h, lo in zip(b.t, b.hi, b.lo, strict=False) if _finite(h) and _finite(lo)]  # type: ignore[arg-type]
        lower = [(px(t), py(lo)) for t, h, lo in zip(b.t, b.hi, b.lo, strict=False) if _finite(h) and _finite(lo)]  # type: ignore[arg-type]
        if len(upper) >= 2:
            pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in upper + lower[::-1])
            out.append(f'<polygon class="band" points="{pts}" data-signal="{escape(b.name)} band"/>')
    for i, ln in enumerate(c.lines):
        color = PALETTE[i % len(PALETTE)]
        segs: list[list[str]] = [[]]
        n = 0
        for t, v in zip(ln.t, ln.v, strict=False):
            if _finite(v):
                segs[-1].append(f"{px(t):.1f},{py(float(v)):.1f}")  # type: ignore[arg-type]
                n += 1
            elif segs[-1]:
                segs.append([])
        out.append(f'<g class="series" data-signal="{escape(ln.name)}" data-points="{n}" stroke="{color}">')
        for s in segs:
            if len(s) >= 2:
                out.append(f'<polyline fill="none" points="{" ".join(s)}"/>')
            elif len(s) == 1:
                x, y = s[0].split(",")
                out.append(f'<circle cx="{x}" cy="{y}" r="1.5" fill="{color}"/>')
        out.append("</g>")
    if b is not None:
        pts = [(px(t), py(float(v))) for t, v in zip(b.t, b.v, strict=False) if _finite(v)]  # type: ignore[arg-type]
        out.append(f'<g class="series estimate" data-signal="{escape(b.name)}" data-points="{len(pts)}">')
        if len(pts) >= 2:
            out.append(f'<polyline fill="none" stroke="{ESTIMATE}" stroke-dasharray="4 3" points="'
                       + " ".join(f"{x:.1f},{y:.1f}" for x, y in pts) + '"/>')  # fmt: skip
        out.extend(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="2.5" fill="{ESTIMATE}"/>' for x, y in pts)
        out.append("</g>")
    # legend
    lx = ml + 4
    names = [ln.name for ln in c.lines] + ([f"{b.name} ± band"] if b is not None else [])
    for i, name in enumerate(names):
        color = ESTIMATE if b is not None and i == len(names) - 1 else PALETTE[i % len(PALETTE)]
        out.append(f'<rect x="{lx}" y="{mt + 4}" width="8" height="8" fill="{color}"/>')
        out.append(f'<text x="{lx + 11}" y="{mt + 12}" class="legend">{escape(name)}</text>')
        lx += 14 + 7 * len(name)
    out.append("</svg>")
    return "".join(out)
