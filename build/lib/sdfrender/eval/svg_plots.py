"""Small self-contained SVG charts for the HTML reports: a line chart, a strip chart and a grouped bar chart.

Inline SVG keeps a report one offline folder with no plotting dependency.
Each function returns an ``<svg>`` element as a string.
"""

from __future__ import annotations

import math
import statistics
from html import escape

WIDTH, HEIGHT = 560, 280
MARGIN_LEFT, MARGIN_RIGHT, MARGIN_TOP, MARGIN_BOTTOM = 64, 16, 28, 44
PALETTE = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f")


def nice_ticks(low: float, high: float, count: int = 5) -> list[float]:
    """Round tick values covering [low, high]."""
    if high <= low:
        high = low + (abs(low) or 1.0)
    raw = (high - low) / count
    magnitude = 10 ** math.floor(math.log10(raw))
    step = next(factor * magnitude for factor in (1, 2, 2.5, 5, 10) if factor * magnitude >= raw)
    first = math.floor(low / step) * step
    return [first + index * step for index in range(int(math.ceil((high - first) / step)) + 1)]


def _label(value: float) -> str:
    return f"{value:.0f}" if abs(value) >= 1000 and value == int(value) else f"{value:.3g}"


class _Axes:
    """A plot area mapping data to pixels, linear or log10 in y."""

    def __init__(self, x_range: tuple[float, float], y_values: list[float], log_y: bool = False, zero_y: bool = False):
        self.x0, self.x1 = x_range if x_range[1] > x_range[0] else (x_range[0] - 0.5, x_range[0] + 0.5)
        self.log_y = log_y
        values = [v for v in y_values if v is not None and math.isfinite(v) and (v > 0 or not log_y)]
        if log_y:
            low, high = math.floor(math.log10(min(values))), math.ceil(math.log10(max(values)))
            self.y_ticks = [10.0**e for e in range(low, max(high, low + 1) + 1)]
        else:
            low, high = min(values + ([0.0] if zero_y else [])), max(values)
            self.y_ticks = nice_ticks(low, high)
        self.y0, self.y1 = self._y(self.y_ticks[0]), self._y(self.y_ticks[-1])

    def _y(self, value: float) -> float:
        return math.log10(value) if self.log_y else value

    def px(self, x: float) -> float:
        return MARGIN_LEFT + (x - self.x0) / (self.x1 - self.x0) * (WIDTH - MARGIN_LEFT - MARGIN_RIGHT)

    def py(self, y: float) -> float:
        return HEIGHT - MARGIN_BOTTOM - (self._y(y) - self.y0) / (self.y1 - self.y0) * (HEIGHT - MARGIN_TOP - MARGIN_BOTTOM)

    def frame(self, title: str, x_label: str, y_label: str) -> list[str]:
        parts = [f'<text x="{WIDTH / 2}" y="16" text-anchor="middle" font-weight="bold">{escape(title)}</text>',
                 f'<text x="{WIDTH / 2}" y="{HEIGHT - 6}" text-anchor="middle">{escape(x_label)}</text>',
                 f'<text transform="translate(14 {HEIGHT / 2}) rotate(-90)" text-anchor="middle">{escape(y_label)}</text>']
        for tick in self.y_ticks:
            y = self.py(tick)
            parts.append(f'<line x1="{MARGIN_LEFT}" x2="{WIDTH - MARGIN_RIGHT}" y1="{y:.1f}" y2="{y:.1f}" stroke="#ddd"/>')
            parts.append(f'<text x="{MARGIN_LEFT - 4}" y="{y + 4:.1f}" text-anchor="end">{_label(tick)}</text>')
        bottom = HEIGHT - MARGIN_BOTTOM
        parts.append(f'<line x1="{MARGIN_LEFT}" x2="{WIDTH - MARGIN_RIGHT}" y1="{bottom}" y2="{bottom}" stroke="#333"/>')
        parts.append(f'<line x1="{MARGIN_LEFT}" x2="{MARGIN_LEFT}" y1="{MARGIN_TOP}" y2="{bottom}" stroke="#333"/>')
        return parts


def _svg(parts: list[str], height: int = HEIGHT) -> str:
    body = "\n".join(parts)
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{WIDTH}" height="{height}" viewBox="0 0 {WIDTH} {height}" '
            f'font-family="sans-serif" font-size="11">\n{body}\n</svg>')


def _legend(names: list[str], y: float = MARGIN_TOP + 4) -> list[str]:
    parts = []
    for index, name in enumerate(names):
        x = WIDTH - MARGIN_RIGHT - 150
        parts.append(f'<rect x="{x}" y="{y + 14 * index}" width="10" height="10" fill="{PALETTE[index % len(PALETTE)]}"/>')
        parts.append(f'<text x="{x + 14}" y="{y + 9 + 14 * index}">{escape(name)}</text>')
    return parts


def line_chart(series: dict[str, tuple[list[float], list[float]]], title: str, x_label: str, y_label: str,
               log_y: bool = False) -> str:
    """One polyline per named series of (xs, ys)."""
    xs = [x for points in series.values() for x in points[0]]
    axes = _Axes((min(xs), max(xs)), [y for points in series.values() for y in points[1]], log_y)
    parts = axes.frame(title, x_label, y_label)
    for tick in nice_ticks(axes.x0, axes.x1):
        if axes.x0 <= tick <= axes.x1:
            parts.append(f'<text x="{axes.px(tick):.1f}" y="{HEIGHT - MARGIN_BOTTOM + 14}" text-anchor="middle">{_label(tick)}</text>')
    for index, (name, (x_values, y_values)) in enumerate(series.items()):
        points = " ".join(f"{axes.px(x):.1f},{axes.py(y):.1f}" for x, y in zip(x_values, y_values) if not log_y or y > 0)
        parts.append(f'<polyline fill="none" stroke="{PALETTE[index % len(PALETTE)]}" stroke-width="1.5" points="{points}">'
                     f'<title>{escape(name)}</title></polyline>')
    if len(series) > 1:
        parts += _legend(list(series))
    return _svg(parts)


def strip_chart(values: dict[str, float], title: str, unit: str) -> str:
    """One dot per labelled value (hover shows the label) and a line at the median."""
    finite = {label: v for label, v in values.items() if v is not None and math.isfinite(v)}
    axes = _Axes((0.0, 1.0), list(finite.values()) or [0.0, 1.0])
    parts = axes.frame(title, f"{len(finite)} shapes", unit)
    for index, (label, value) in enumerate(sorted(finite.items())):
        jitter = 0.2 + 0.6 * ((index * 0.618034) % 1.0)
        parts.append(f'<circle cx="{axes.px(jitter):.1f}" cy="{axes.py(value):.1f}" r="4" fill="{PALETTE[0]}" '
                     f'fill-opacity="0.7"><title>{escape(label)}: {value:.4g}</title></circle>')
    if finite:
        median = statistics.median(finite.values())
        y = axes.py(median)
        parts.append(f'<line x1="{axes.px(0.1):.1f}" x2="{axes.px(0.9):.1f}" y1="{y:.1f}" y2="{y:.1f}" stroke="{PALETTE[3]}" '
                     f'stroke-width="2"><title>median {median:.4g}</title></line>')
    return _svg(parts)


def bar_chart(groups: list[str], series: dict[str, list[float | None]], title: str, y_label: str) -> str:
    """Grouped bars: one group per label in ``groups``, one bar per named series within it."""
    values = [v for bars in series.values() for v in bars if v is not None and math.isfinite(v)]
    axes = _Axes((0.0, float(len(groups))), values or [0.0, 1.0], zero_y=True)
    parts = axes.frame(title, "", y_label)
    width = 0.8 / max(len(series), 1)
    for index, (name, bars) in enumerate(series.items()):
        for group, value in enumerate(bars):
            if value is None or not math.isfinite(value):
                continue
            left, right = axes.px(group + 0.1 + index * width), axes.px(group + 0.1 + (index + 1) * width)
            top, bottom = axes.py(max(value, axes.y_ticks[0])), axes.py(axes.y_ticks[0])
            parts.append(f'<rect x="{left:.1f}" y="{top:.1f}" width="{right - left - 1:.1f}" height="{bottom - top:.1f}" '
                         f'fill="{PALETTE[index % len(PALETTE)]}"><title>{escape(groups[group])}, {escape(name)}: '
                         f'{value:.4g}</title></rect>')
    for group, label in enumerate(groups):
        x, y = axes.px(group + 0.5), HEIGHT - MARGIN_BOTTOM + 10
        parts.append(f'<text transform="translate({x:.1f} {y}) rotate(20)" font-size="9">{escape(label)}</text>')
    if len(series) > 1:
        parts += _legend(list(series))
    return _svg(parts, HEIGHT + 30)
