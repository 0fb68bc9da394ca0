"""Charts as clean inline SVG: the run report and the daemon's /stats page draw with these,
so both stay self-contained (nothing loaded from anywhere, no scripts).

Every chart is a pure function of plain numbers returning an ``<svg>`` string. Limits
are always inside the axes (a chart that hides its limit lines says nothing), values
beyond the axes are clipped to the edge and marked, and missing values (None or NaN) are
left out. Text (titles, labels, pose ids) is escaped.
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from dataclasses import dataclass

GREEN, RED, GREY, INK = "#1b7f3b", "#b3261e", "#6b7280", "#1d1f21"
BAND = "#e6f4ea"
PALETTE = ("#0b57d0", "#b3261e", "#8a5a00", "#1b7f3b", "#7b1fa2", "#00838f")
WIDTH = 720  # viewBox units; the charts scale to the page width
PAD_LEFT, PAD_RIGHT, PAD_TOP, PAD_BOTTOM = 64, 16, 30, 40


def _esc(value: object) -> str:
    return html.escape(str(value), quote=True)


def _finite(v: float | None) -> bool:
    return v is not None and isinstance(v, int | float) and math.isfinite(v)


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """Round tick values covering lo … hi (about ``count`` of them)."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(count, 1)
    magnitude = 10 ** math.floor(math.log10(raw))
    step = next(m * magnitude for m in (1, 2, 2.5, 5, 10) if m * magnitude >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks, t = [], first
    while t <= hi + step * 1e-9:
        ticks.append(0.0 if abs(t) < step * 1e-9 else t)
        t += step
    return ticks


def _tick_text(v: float) -> str:
    return f"{v:.6g}"


@dataclass(frozen=True)
class Series:
    """Points to draw: ``ys`` against ``xs`` (None: a gap), joined when ``line``.

    ``titles``: each point's tooltip (what run it is), ``links``: where clicking it goes
    (its report), ``bad``: points drawn red whatever ``flag`` says. ``step``: drawn as a
    dashed step line through the points (a limit that may change from one run to the
    next), no markers. ``dots=False``: a line without its points' markers (a dense
    trace)."""

    name: str
    xs: Sequence[float]
    ys: Sequence[float | None]
    colour: str = PALETTE[0]
    line: bool = False
    titles: Sequence[str] | None = None
    links: Sequence[str | None] | None = None
    bad: Sequence[bool] | None = None
    step: bool = False
    dots: bool = True


@dataclass(frozen=True)
class HLine:
    """A horizontal reference: a limit (dashed red), a centre line, a control limit."""

    y: float
    label: str
    colour: str = RED
    dash: str = "5 3"


class _Frame:
    def __init__(self, x_range: tuple[float, float], y_range: tuple[float, float],
                 height: int) -> None:
        self.x0, self.x1 = x_range
        self.y0, self.y1 = y_range
        self.left, self.top = PAD_LEFT, PAD_TOP
        self.w = WIDTH - PAD_LEFT - PAD_RIGHT
        self.h = height - PAD_TOP - PAD_BOTTOM

    def x(self, v: float) -> float:
        span = self.x1 - self.x0 or 1.0
        return self.left + (v - self.x0) / span * self.w

    def y(self, v: float) -> float:
        span = self.y1 - self.y0 or 1.0
        return self.top + (self.y1 - v) / span * self.h

    def clip_y(self, v: float) -> tuple[float, bool]:
        inside = self.y0 <= v <= self.y1
        return self.y(min(max(v, self.y0), self.y1)), not inside


def _open(title: str, height: int) -> list[str]:
    return [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {WIDTH} {height}" '
        f'class="chart" role="img" aria-label="{_esc(title)}">',
        f'<text x="{PAD_LEFT}" y="18" font-size="13" font-weight="bold" fill="{INK}">'
        f"{_esc(title)}</text>",
    ]


def _axes(f: _Frame, x_label: str, y_label: str, x_ticks: Sequence[tuple[float, str]] | None,
          y_ticks: Sequence[float]) -> list[str]:
    out = [
        f'<rect x="{f.left}" y="{f.top}" width="{f.w}" height="{f.h}" fill="none" '
        f'stroke="#bbb"/>'
    ]
    for v in y_ticks:
        y = f.y(v)
        out.append(f'<line x1="{f.left}" x2="{f.left + f.w}" y1="{y:.1f}" y2="{y:.1f}" '
                   f'stroke="#eee"/>')
        out.append(f'<text x="{f.left - 5}" y="{y + 3.5:.1f}" font-size="10" '
                   f'text-anchor="end" fill="{INK}">{_esc(_tick_text(v))}</text>')
    for v, label in x_ticks or ():
        x = f.x(v)
        out.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{f.top + f.h}" y2="{f.top + f.h + 4}" '
                   f'stroke="#999"/>')
        out.append(f'<text x="{x:.1f}" y="{f.top + f.h + 15}" font-size="10" '
                   f'text-anchor="middle" fill="{INK}">{_esc(label)}</text>')
    mid = f.top + f.h / 2
    out.append(f'<text x="14" y="{mid:.1f}" font-size="11" text-anchor="middle" fill="{INK}" '
               f'transform="rotate(-90 14 {mid:.1f})">{_esc(y_label)}</text>')
    out.append(f'<text x="{f.left + f.w / 2:.1f}" y="{f.top + f.h + 33}" font-size="11" '
               f'text-anchor="middle" fill="{INK}">{_esc(x_label)}</text>')
    return out


def _y_range(values: Sequence[float], refs: Sequence[float]) -> tuple[float, float]:
    """An axis range holding every value and every reference line, with a margin."""
    points = [v for v in (*values, *refs) if _finite(v)]
    if not points:
        return -1.0, 1.0
    lo, hi = min(points), max(points)
    if hi - lo < 1e-12:
        lo, hi = lo - (abs(lo) or 1.0) * 0.1, hi + (abs(hi) or 1.0) * 0.1
    margin = (hi - lo) * 0.08
    return lo - margin, hi + margin


LABEL_GAP = 11.0  # px between two lines' labels (their font is 9.5 px): never on each other


def _label_ys(f: _Frame, ys: Sequence[float]) -> list[float]:
    """Each line's label just above it, moved apart where lines are close (UCL, centre,
    LCL and a limit can be a pixel apart), kept inside the plot."""
    order = sorted(range(len(ys)), key=lambda i: ys[i])
    placed = [0.0] * len(ys)
    last = -math.inf
    for i in order:
        last = placed[i] = max(ys[i] - 3.0, last + LABEL_GAP)
    bottom = f.top + f.h - 2.0
    for i in reversed(order):  # pushed past the bottom: back up, keeping the gaps
        if placed[i] > bottom:
            placed[i] = bottom
        bottom = placed[i] - LABEL_GAP
    return placed


def _hlines(f: _Frame, lines: Sequence[HLine]) -> list[str]:
    out = []
    ys = [f.y(line.y) for line in lines]
    for line, y, label_y in zip(lines, ys, _label_ys(f, ys), strict=True):
        out.append(f'<line x1="{f.left}" x2="{f.left + f.w}" y1="{y:.1f}" y2="{y:.1f}" '
                   f'stroke="{line.colour}" stroke-width="1.3" stroke-dasharray="{line.dash}"/>')
        out.append(f'<text x="{f.left + f.w - 3}" y="{label_y:.1f}" font-size="9.5" '
                   f'text-anchor="end" fill="{line.colour}">{_esc(line.label)}</text>')
    return out


def _band(f: _Frame, band: tuple[float, float] | None) -> list[str]:
    if band is None:
        return []
    top, bottom = f.y(min(band[1], f.y1)), f.y(max(band[0], f.y0))
    return [f'<rect x="{f.left}" y="{top:.1f}" width="{f.w}" height="{max(bottom - top, 0):.1f}" '
            f'fill="{BAND}"/>']


def _legend(series: Sequence[Series], height: int) -> list[str]:
    if len(series) < 2:
        return []
    widths = [14 + 7 * len(s.name) + 16 for s in series]
    out, x = [], WIDTH - PAD_RIGHT - sum(widths) + 8  # right-aligned, clear of the title
    for s in series:
        out.append(f'<circle cx="{x}" cy="14" r="4" fill="{s.colour}"/>')
        out.append(f'<text x="{x + 7}" y="18" font-size="11" fill="{INK}">{_esc(s.name)}</text>')
        x += 14 + 7 * len(s.name) + 16
    return out


def plot(
    title: str,
    series: Sequence[Series],
    *,
    x_label: str,
    y_label: str,
    lines: Sequence[HLine] = (),
    band: tuple[float, float] | None = None,
    x_range: tuple[float, float] | None = None,
    x_ticks: Sequence[tuple[float, str]] | None = None,
    flag: tuple[float, float] | None = None,
    markers: Sequence[tuple[float, str]] = (),
    height: int = 240,
) -> str:
    """Points (and lines) of one or more series, with reference lines and a band; points
    outside ``flag`` (low, high) are drawn red; ``markers``: labelled vertical lines (where
    something changed)."""
    xs = [x for s in series for x in s.xs if _finite(x)]
    if x_range is None:
        lo, hi = (min(xs), max(xs)) if xs else (0.0, 1.0)
        pad = (hi - lo) * 0.04 or 0.5
        x_range = (lo - pad, hi + pad)
    refs = [line.y for line in lines] + list(band or ())
    f = _Frame(x_range, _y_range([y for s in series for y in s.ys if _finite(y)], refs),
               height)
    if x_ticks is None:
        x_ticks = [(v, _tick_text(v)) for v in nice_ticks(*x_range, count=8)]
    out = _open(title, height) + _band(f, band)
    out += _axes(f, x_label, y_label, x_ticks, nice_ticks(f.y0, f.y1))
    out += _hlines(f, lines) + _vlines(f, markers) + _legend(series, height)
    for s in series:
        if s.step:
            out += _steps(f, s)
            continue
        points = []
        for x, y in zip(s.xs, s.ys, strict=True):
            if not (_finite(x) and _finite(y)):
                points.append(None)
                continue
            py, clipped = f.clip_y(y)
            points.append((f.x(x), py, y, clipped))
        if s.line:
            run: list[str] = []
            for p in [*points, None]:
                if p is None:
                    if len(run) > 1:
                        out.append(f'<polyline points="{" ".join(run)}" fill="none" '
                                   f'stroke="{s.colour}" stroke-width="1.4"/>')
                    run = []
                else:
                    run.append(f"{p[0]:.1f},{p[1]:.1f}")
        for i, p in enumerate(points):
            if p is None or not s.dots:
                continue
            px, py, y, clipped = p
            bad = (flag is not None and not flag[0] <= y <= flag[1]) or bool(
                s.bad and s.bad[i])
            colour = RED if bad else s.colour
            title = f"<title>{_esc(s.titles[i])}</title>" if s.titles else ""
            shape = (f'<path d="M{px - 4:.1f},{py:.1f} l4,-5 l4,5 z" fill="{colour}">'
                     f"{title}</path>" if clipped else
                     f'<circle cx="{px:.1f}" cy="{py:.1f}" r="{3.4 if bad else 2.8}" '
                     f'fill="{colour}">{title}</circle>')
            link = s.links[i] if s.links else None
            out.append(f'<a href="{_esc(link)}">{shape}</a>' if link else shape)
    out.append("</svg>")
    return "".join(out)


def _steps(f: _Frame, s: Series) -> list[str]:
    """A dashed step line: each point's value held from half-way to its neighbours."""
    out, run = [], []
    xs = list(s.xs)
    for i, (x, y) in enumerate(zip(xs, s.ys, strict=True)):
        if not (_finite(x) and _finite(y)):
            if len(run) > 1:
                out.append(run)
            run = []
            continue
        half_l = (x - xs[i - 1]) / 2 if i > 0 and _finite(xs[i - 1]) else 0.5
        half_r = (xs[i + 1] - x) / 2 if i + 1 < len(xs) and _finite(xs[i + 1]) else 0.5
        py = f.clip_y(y)[0]
        run += [f"{f.x(x - half_l):.1f},{py:.1f}", f"{f.x(x + half_r):.1f},{py:.1f}"]
    if len(run) > 1:
        out.append(run)
    return [f'<polyline points="{" ".join(r)}" fill="none" stroke="{s.colour}" '
            f'stroke-width="1.3" stroke-dasharray="5 3"><title>{_esc(s.name)}</title>'
            "</polyline>" for r in out]


def _vlines(f: _Frame, markers: Sequence[tuple[float, str]]) -> list[str]:
    out = []
    for x_value, label in markers:
        x = f.x(x_value)
        out.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{f.top}" y2="{f.top + f.h}" '
                   f'stroke="{INK}" stroke-width="1" stroke-dasharray="2 2"/>')
        out.append(f'<text x="{x + 3:.1f}" y="{f.top + 10}" font-size="9.5" '
                   f'fill="{INK}">{_esc(label)}</text>')
    return out


def bars(
    title: str,
    labels: Sequence[str],
    values: Sequence[float | None],
    limit: float,
    unit: str,
    height: int = 230,
) -> str:
    """Signed per-pose values as bars against the ±``limit`` band (the band always shows);
    bars past the limit are red, a pose without a value says n/a."""
    finite = [abs(v) for v in values if _finite(v)]
    top = max(limit, max(finite, default=0.0)) * 1.15 or 1.0
    f = _Frame((0, max(len(values), 1)), (-top, top), height)
    out = _open(title, height) + _band(f, (-limit, limit))
    out += _axes(f, "pose", f"error ({unit})", None, nice_ticks(-top, top))
    out += _hlines(f, [HLine(limit, f"+{limit:g}{unit} limit"),
                       HLine(-limit, f"−{limit:g}{unit} limit")])
    out.append(f'<line x1="{f.left}" x2="{f.left + f.w}" y1="{f.y(0):.1f}" y2="{f.y(0):.1f}" '
               f'stroke="#555"/>')
    step = f.w / max(len(values), 1)
    for i, (label, v) in enumerate(zip(labels, values, strict=True)):
        cx = f.left + (i + 0.5) * step
        if _finite(v):
            y0, y1 = sorted((f.y(0.0), f.y(max(-top, min(top, v)))))
            colour = GREEN if abs(v) <= limit else RED
            out.append(f'<rect x="{cx - step * 0.35:.1f}" y="{y0:.1f}" width="{step * 0.7:.1f}" '
                       f'height="{max(y1 - y0, 0.8):.1f}" fill="{colour}"><title>{_esc(label)}: '
                       f"{v:+.4g}{_esc(unit)}</title></rect>")
        else:
            out.append(f'<text x="{cx:.1f}" y="{f.y(0) - 3:.1f}" font-size="8" '
                       f'text-anchor="middle" fill="{GREY}">n/a</text>')
        if len(values) <= 40 or i % 2 == 0:
            ly = f.top + f.h + 11
            out.append(f'<text x="{cx:.1f}" y="{ly}" font-size="8.5" text-anchor="end" '
                       f'transform="rotate(-50 {cx:.1f} {ly})" fill="{INK}">{_esc(label)}</text>')
    out.append("</svg>")
    return "".join(out)


def histogram(
    title: str,
    values: Sequence[float],
    unit: str,
    low: float | None,
    high: float | None,
    bins: int = 20,
    height: int = 220,
    counted: str = "count",
) -> str:
    """How values are distributed against their limits (``low``/``high``, either may be
    open): the axis spans the data and the limits."""
    data = [v for v in values if _finite(v)]
    refs = [v for v in (low, high) if v is not None]
    lo, hi = min([*data, *refs], default=0.0), max([*data, *refs], default=1.0)
    if hi - lo < 1e-12:
        lo, hi = lo - 1.0, hi + 1.0
    pad = (hi - lo) * 0.05
    lo, hi = lo - pad, hi + pad
    width = (hi - lo) / bins
    counts = [0] * bins
    for v in data:
        counts[min(int((v - lo) / width), bins - 1)] += 1
    f = _Frame((lo, hi), (0, max(counts, default=1) * 1.15 or 1), height)
    out = _open(title, height)
    out += _axes(f, unit, counted, [(v, _tick_text(v)) for v in nice_ticks(lo, hi, 8)],
                 [t for t in nice_ticks(0, f.y1) if t == int(t)])
    for i, c in enumerate(counts):
        if c:
            x0, x1 = f.x(lo + i * width), f.x(lo + (i + 1) * width)
            inside = (low is None or lo + (i + 1) * width >= low) and (
                high is None or lo + i * width <= high)
            out.append(f'<rect x="{x0 + 0.5:.1f}" y="{f.y(c):.1f}" width="{x1 - x0 - 1:.1f}" '
                       f'height="{f.y(0) - f.y(c):.1f}" fill="{PALETTE[0] if inside else RED}"/>')
    for v, label, side in ((low, "low limit", 1), (high, "high limit", -1)):
        if v is not None:
            x = f.x(v)
            anchor = "start" if side > 0 else "end"
            out.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="{f.top}" y2="{f.top + f.h}" '
                       f'stroke="{RED}" stroke-width="1.3" stroke-dasharray="5 3"/>')
            out.append(f'<text x="{x + 3 * side:.1f}" y="{f.top + 11}" font-size="9.5" '
                       f'text-anchor="{anchor}" fill="{RED}">{_esc(label)} {v:g}</text>')
    out.append("</svg>")
    return "".join(out)
