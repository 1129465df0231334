"""Small, dependency-free SVG charts for the flight-log report (``companion review``).

Each function returns one SVG document as text; the report embeds it as a data URI, so the HTML file
stands alone. Long series are thinned to at most ``MAX_POINTS`` per line by keeping each bucket's
minimum and maximum, so spikes (a gap, a rejected outlier) stay visible.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Sequence

import numpy as np

MAX_POINTS = 1500
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf")
_FONT = 'font-family="sans-serif" font-size="11"'


def data_uri(svg: str) -> str:
    return "data:image/svg+xml;base64," + base64.b64encode(svg.encode()).decode()


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """Round tick values spanning [lo, hi] (steps of 1, 2 or 5 times a power of ten)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return []
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(count, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    start = math.ceil(lo / step) * step
    ticks = []
    t = start
    while t <= hi + 1e-9 * step:
        ticks.append(round(t, 12))
        t += step
    return ticks


def thin(x: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """At most ~max_points samples: each bucket's min and max, in time order."""
    n = len(x)
    if n <= max_points:
        return x, y
    buckets = max_points // 2
    edges = np.linspace(0, n, buckets + 1).astype(int)
    keep = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b <= a:
            continue
        seg = y[a:b]
        finite = np.isfinite(seg)
        if not finite.any():
            keep.append(a)
            continue
        i_min = a + int(np.nanargmin(np.where(finite, seg, np.inf)))
        i_max = a + int(np.nanargmax(np.where(finite, seg, -np.inf)))
        keep.extend(sorted({i_min, i_max}))
    idx = np.array(keep)
    return x[idx], y[idx]


class _Frame:
    """Maps data to pixels inside the plotting area, and draws the axes."""

    def __init__(self, width, height, xlim, ylim, title, xlabel, ylabel, equal=False, xticks=True):
        self.w, self.h = width, height
        self.left, self.right, self.top, self.bottom = 58, 12, 24, 34
        (x0, x1), (y0, y1) = xlim, ylim
        if x1 <= x0:
            x1 = x0 + 1.0
        if y1 <= y0:
            y0, y1 = y0 - 0.5, y1 + 0.5
        if equal:  # the same metres per pixel on both axes (a map)
            pw, ph = width - self.left - self.right, height - self.top - self.bottom
            scale = max((x1 - x0) / pw, (y1 - y0) / ph)
            cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
            x0, x1 = cx - 0.5 * scale * pw, cx + 0.5 * scale * pw
            y0, y1 = cy - 0.5 * scale * ph, cy + 0.5 * scale * ph
        self.x0, self.x1, self.y0, self.y1 = x0, x1, y0, y1
        self.parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
                      f'viewBox="0 0 {width} {height}">', f'<rect width="{width}" height="{height}" fill="white"/>',
                      f'<text x="{width / 2:.0f}" y="15" text-anchor="middle" {_FONT} font-weight="bold">'
                      f'{html.escape(title)}</text>']
        self._axes(xlabel, ylabel, xticks)

    def px(self, x):
        return self.left + (np.asarray(x, float) - self.x0) / (self.x1 - self.x0) * (self.w - self.left - self.right)

    def py(self, y):
        return self.h - self.bottom - (np.asarray(y, float) - self.y0) / (self.y1 - self.y0) * \
            (self.h - self.top - self.bottom)

    def _axes(self, xlabel, ylabel, xticks):
        L, R, T, B = self.left, self.w - self.right, self.top, self.h - self.bottom
        p = self.parts
        for t in nice_ticks(self.x0, self.x1, 8) if xticks else ():
            x = float(self.px(t))
            p.append(f'<line x1="{x:.1f}" y1="{T}" x2="{x:.1f}" y2="{B}" stroke="#eee"/>')
            p.append(f'<text x="{x:.1f}" y="{B + 13}" text-anchor="middle" {_FONT}>{_fmt(t)}</text>')
        for t in nice_ticks(self.y0, self.y1, 5):
            y = float(self.py(t))
            p.append(f'<line x1="{L}" y1="{y:.1f}" x2="{R}" y2="{y:.1f}" stroke="#eee"/>')
            p.append(f'<text x="{L - 4}" y="{y + 4:.1f}" text-anchor="end" {_FONT}>{_fmt(t)}</text>')
        p.append(f'<rect x="{L}" y="{T}" width="{R - L}" height="{B - T}" fill="none" stroke="#888"/>')
        p.append(f'<text x="{(L + R) / 2:.0f}" y="{self.h - 4}" text-anchor="middle" {_FONT}>'
                 f'{html.escape(xlabel)}</text>')
        p.append(f'<text x="12" y="{(T + B) / 2:.0f}" text-anchor="middle" {_FONT} '
                 f'transform="rotate(-90 12 {(T + B) / 2:.0f})">{html.escape(ylabel)}</text>')

    def polyline(self, x, y, color, width=1.2, dash=""):
        x, y = np.asarray(x, float), np.asarray(y, float)
        ok = np.isfinite(x) & np.isfinite(y)
        # a NaN breaks the line: draw each finite run separately
        runs = np.split(np.arange(len(x)), np.where(~ok)[0])
        for r in runs:
            r = r[ok[r]]
            if len(r) < 2:
                continue
            pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(self.px(x[r]), self.py(y[r]), strict=True))
            d = f' stroke-dasharray="{dash}"' if dash else ""
            self.parts.append(f'<polyline points="{pts}" fill="none" stroke="{color}" stroke-width="{width}"{d}/>')

    def band(self, x, lo, hi, color):
        x, lo, hi = (np.asarray(a, float) for a in (x, lo, hi))
        ok = np.isfinite(x) & np.isfinite(lo) & np.isfinite(hi)
        if ok.sum() < 2:
            return
        x, lo, hi = x[ok], lo[ok], hi[ok]
        xs = np.concatenate([x, x[::-1]])
        ys = np.concatenate([hi, lo[::-1]])
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(self.px(xs), self.py(ys), strict=True))
        self.parts.append(f'<polygon points="{pts}" fill="{color}" fill-opacity="0.18" stroke="none"/>')

    def hline(self, y, color, label):
        if not (self.y0 <= y <= self.y1):
            return
        py = float(self.py(y))
        self.parts.append(f'<line x1="{self.left}" y1="{py:.1f}" x2="{self.w - self.right}" y2="{py:.1f}" '
                          f'stroke="{color}" stroke-dasharray="5,3"/>')
        self.parts.append(f'<text x="{self.w - self.right - 4}" y="{py - 3:.1f}" text-anchor="end" {_FONT} '
                          f'fill="{color}">{html.escape(label)}</text>')

    def legend(self, labels_colors):
        x = self.left + 8
        for label, color in labels_colors:
            self.parts.append(f'<rect x="{x}" y="{self.top + 6}" width="10" height="3" fill="{color}"/>')
            self.parts.append(f'<text x="{x + 14}" y="{self.top + 11}" {_FONT}>{html.escape(label)}</text>')
            x += 22 + 6.5 * len(label)

    def svg(self) -> str:
        return "\n".join(self.parts + ["</svg>"])


def _fmt(v: float) -> str:
    return f"{v:g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.1e}"


def _limits(arrays: Sequence[np.ndarray], pad: float = 0.05) -> tuple[float, float]:
    vals = [np.asarray(a, float)[np.isfinite(a)] for a in arrays if len(a)]
    vals = [v for v in vals if v.size]
    if not vals:
        return 0.0, 1.0
    lo, hi = float(min(v.min() for v in vals)), float(max(v.max() for v in vals))
    span = hi - lo if hi > lo else max(abs(hi), 1.0)
    return lo - pad * span, hi + pad * span


def line_chart(series, title: str, xlabel: str, ylabel: str, *, bands=(), hlines=(), width=760, height=230,
               ylim: tuple[float, float] | None = None) -> str:
    """series: (label, x, y[, color]); bands: (x, lo, hi, color); hlines: (y, color, label)."""
    thinned = []
    for i, s in enumerate(series):
        label, x, y = s[0], np.asarray(s[1], float), np.asarray(s[2], float)
        color = s[3] if len(s) > 3 else PALETTE[i % len(PALETTE)]
        thinned.append((label, *thin(x, y), color))
    thin_bands = []
    for x, lo, hi, color in bands:
        x, lo, hi = np.asarray(x, float), np.asarray(lo, float), np.asarray(hi, float)
        if len(x) > MAX_POINTS:
            idx = np.linspace(0, len(x) - 1, MAX_POINTS).astype(int)
            x, lo, hi = x[idx], lo[idx], hi[idx]
        thin_bands.append((x, lo, hi, color))
    xs = [s[1] for s in thinned] + [b[0] for b in thin_bands]
    ys = [s[2] for s in thinned] + [b[1] for b in thin_bands] + [b[2] for b in thin_bands]
    if ylim is None:
        ylim = _limits(ys + [np.array([h[0] for h in hlines])] if hlines else ys)
    f = _Frame(width, height, _limits(xs, 0.0), ylim, title, xlabel, ylabel)
    for x, lo, hi, color in thin_bands:
        f.band(x, lo, hi, color)
    for _label, x, y, color in thinned:
        f.polyline(x, y, color)
    for y, color, label in hlines:
        f.hline(y, color, label)
    f.legend([(s[0], s[3]) for s in thinned if s[0]])
    return f.svg()


def track_chart(east_m, north_m, title: str, *, extra=(), width=480, height=400) -> str:
    """The flight track seen from above: east right, north up, one metre the same on both axes."""
    east_m, north_m = thin(np.asarray(east_m, float), np.asarray(north_m, float))
    f = _Frame(width, height, _limits([east_m]), _limits([north_m]), title, "east, m", "north, m", equal=True)
    f.polyline(east_m, north_m, PALETTE[0])
    for _label, e, n, color in extra:
        f.polyline(*thin(np.asarray(e, float), np.asarray(n, float)), color, dash="4,3")
    if len(east_m):
        x, y = float(f.px(east_m[0])), float(f.py(north_m[0]))
        f.parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="4" fill="{PALETTE[2]}"/>')
    f.legend([("track", PALETTE[0]), ("start", PALETTE[2])] + [(e[0], e[3]) for e in extra])
    return f.svg()


def bar_chart(labels: Sequence[str], values: Sequence[float], title: str, ylabel: str, width=760, height=230) -> str:
    n = max(len(labels), 1)
    top = max([float(v) for v in values] + [1.0])
    f = _Frame(width, height, (0.0, float(n)), (0.0, top * 1.15), title, "", ylabel, xticks=False)
    bw = (f.w - f.left - f.right) / n
    for i, (label, v) in enumerate(zip(labels, values, strict=True)):
        x = f.left + i * bw + 0.15 * bw
        y = float(f.py(v))
        f.parts.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{0.7 * bw:.1f}" height="{f.h - f.bottom - y:.1f}" '
                       f'fill="{PALETTE[i % len(PALETTE)]}"/>')
        f.parts.append(f'<text x="{x + 0.35 * bw:.1f}" y="{y - 3:.1f}" text-anchor="middle" {_FONT}>{v:g}</text>')
        f.parts.append(f'<text x="{x + 0.35 * bw:.1f}" y="{f.h - f.bottom + 13}" text-anchor="middle" {_FONT}>'
                       f'{html.escape(label[:24])}</text>')
    return f.svg()


def arrow_map(points, title: str, *, width=760, height=420, mps_px=10.0) -> str:
    """Arrows on a map: ``points`` are (label, east_m, north_m, wind_e_mps, wind_n_mps), each an arrow from
    its place the way the wind blows, ``mps_px`` pixels per m/s; east right, north up, equal scales."""
    pts = [p for p in points if all(math.isfinite(v) for v in p[1:])]
    e = np.array([p[1] for p in pts]) if pts else np.zeros(0)
    n = np.array([p[2] for p in pts]) if pts else np.zeros(0)
    span = max(float(np.ptp(e)) if len(e) else 0.0, float(np.ptp(n)) if len(n) else 0.0, 100.0)
    lim_e = (float(e.mean()) - 0.6 * span, float(e.mean()) + 0.6 * span) if len(e) else (-50.0, 50.0)
    lim_n = (float(n.mean()) - 0.6 * span, float(n.mean()) + 0.6 * span) if len(n) else (-50.0, 50.0)
    f = _Frame(width, height, lim_e, lim_n, title, "east, m", "north, m", equal=True)
    for i, (label, pe, pn, we, wn) in enumerate(pts):
        x, y = float(f.px(pe)), float(f.py(pn))
        x2, y2 = x + mps_px * we, y - mps_px * wn
        color = PALETTE[i % len(PALETTE)]
        f.parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="2.5" fill="{color}"/>')
        f.parts.append(f'<line x1="{x:.1f}" y1="{y:.1f}" x2="{x2:.1f}" y2="{y2:.1f}" stroke="{color}" '
                       f'stroke-width="2"/>')
        ang = math.atan2(y2 - y, x2 - x)
        for side in (-0.5, 0.5):  # the head
            hx, hy = x2 - 7 * math.cos(ang + side), y2 - 7 * math.sin(ang + side)
            f.parts.append(f'<line x1="{x2:.1f}" y1="{y2:.1f}" x2="{hx:.1f}" y2="{hy:.1f}" stroke="{color}" '
                           f'stroke-width="2"/>')
        f.parts.append(f'<text x="{x + 4:.1f}" y="{y + 12:.1f}" {_FONT}>{html.escape(str(label)[:18])}</text>')
    f.parts.append(f'<text x="{f.left + 6}" y="{f.h - f.bottom - 6}" {_FONT}>arrow: {mps_px:g} px per m/s, '
                   'the way the wind blows</text>')
    return f.svg()
