"""The one figure style of jaxfish (CLI, scripts, docs): Bode plots as control engineers read
them, frequency axes in Hz, outliers clipped with a note, legends beside the data.

Private and never imported by the library's computations (the library returns numbers; only
the CLI, the scripts and the docs draw). matplotlib is imported when a figure is drawn, on
the non-interactive Agg canvas, and the style applies inside `style()` only: nothing global
of the caller's matplotlib changes.

Conventions of every Bode plot:

- gain in dB (`20 log10 |H|`), phase in degrees, negative = lag, unwrapped across frequency
  (`np.unwrap` in radians, in ascending frequency, from the principal value at the lowest);
- frequency in Hz on a log axis with a label on every 1-2-5 decade step;
- model curves solid over the data's frequency range and dashed beyond it, the legend says so;
- values far outside the bulk (e.g. a runaway gamma) drawn at the axis edge as triangles,
  with a note giving how many and the extreme value.
"""

from __future__ import annotations

import contextlib
import functools
import pathlib
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

#: rcParams of every jaxfish figure.
STYLE: dict[Any, Any] = {
    "figure.dpi": 100,
    "savefig.dpi": 110,
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "axes.grid": True,
    "axes.grid.which": "both",
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "legend.fontsize": 8,
    "legend.framealpha": 0.9,
    "lines.linewidth": 1.6,
    "lines.markersize": 5,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
}

#: Words (with units) for the names of model fields and sweep axes, for titles and labels.
NAMES = {
    "freq_hz": "stimulus frequency (Hz)",
    "k1": "pathway gain $k_1$",
    "k2": "pathway gain $k_2$",
    "k3": "pathway pole $k_3$ (1/s)",
    "k4": "internal-model gain $k_4$",
    "zeta": r"internal-model damping $\zeta$",
    "tau": r"sensorimotor delay $\tau$ (s)",
    "gamma": r"adaptive gain $\gamma$",
    "amplitude": "stimulus amplitude",
}

BEYOND_DATA = "dashed: beyond the data's frequencies"
BEYOND_GID = "jaxfish-beyond-data"


def describe(name: str) -> str:
    """`name` (a field or axis name) in words, with its unit."""
    return NAMES.get(name, name)


def describe_value(name: str, value: float) -> str:
    """A panel title such as "stimulus at 0.1 Hz" or "internal-model gain $k_4$ = 2"."""
    if name == "freq_hz":
        return f"stimulus at {value:.3g} Hz"
    label = describe(name)
    unit = ""
    if label.endswith(")") and "(" in label:
        label, unit = label[: label.rindex("(")].rstrip(), " " + label[label.rindex("(") + 1 : -1]
    return f"{label} = {value:.3g}{unit}"


@contextlib.contextmanager
def style() -> Iterator:
    """`matplotlib.pyplot` on the Agg canvas with `STYLE` applied, for the `with` block."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with matplotlib.rc_context(STYLE):
        yield plt


def styled(fn):
    """Decorator: `fn` draws inside `style()` (get `pyplot` in it with `pyplot()`)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with style():
            return fn(*args, **kwargs)

    return wrapper


def pyplot():
    """`matplotlib.pyplot` on the Agg canvas (inside `style()` or a `styled` function)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path, *, dpi: float | None = None) -> pathlib.Path:
    """Write `fig` to `path` (PNG; `dpi` defaults to the style's) and close it."""
    import matplotlib.pyplot as plt

    path = pathlib.Path(path)
    fig.savefig(path, dpi=dpi or STYLE["savefig.dpi"])
    plt.close(fig)
    return path


def html(fig, *, alt: str = "") -> str:
    """`fig` as an HTML `<img>` holding its PNG (base64), closed: how a docs page built by
    markdown-exec shows a figure its code drew."""
    import base64
    import html as html_text
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    data = base64.b64encode(buf.getvalue()).decode()
    return f'<img alt="{html_text.escape(alt)}" src="data:image/png;base64,{data}">'


def gain_db(gain) -> np.ndarray:
    """`20 log10(gain)`; a gain that is not positive and finite becomes NaN."""
    g = np.asarray(gain, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.isfinite(g) & (g > 0), 20 * np.log10(np.where(g > 0, g, 1.0)), np.nan)


def unwrap_deg(freq_hz, phase_deg, *, near_deg=None) -> np.ndarray:
    """`phase_deg` unwrapped across ascending `freq_hz` (last axis), in the input's order.

    With `near_deg` (a reference phase at the same frequencies, e.g. a model curve), each
    phase is instead moved by whole turns to lie within 180 deg of it, which keeps sparse
    measured points on the branch of the curve they are drawn against.
    """
    f = np.asarray(freq_hz, dtype=float)
    p = np.asarray(phase_deg, dtype=float)
    if near_deg is not None:
        ref = np.asarray(near_deg, dtype=float)
        return p + 360.0 * np.round((ref - p) / 360.0)
    order = np.argsort(f)
    out = np.array(p, copy=True)
    ok = np.isfinite(p[..., order])
    sorted_p = p[..., order]
    if np.all(ok):
        out[..., order] = np.degrees(np.unwrap(np.radians(sorted_p), axis=-1))
    else:  # unwrap the finite ones only; NaNs stay NaN
        flat, okf = sorted_p.reshape(-1, f.size), ok.reshape(-1, f.size)
        res = np.full_like(flat, np.nan)
        for row, (v, m) in enumerate(zip(flat, okf)):
            res[row, m] = np.degrees(np.unwrap(np.radians(v[m])))
        out[..., order] = res.reshape(sorted_p.shape)
    return out


def phase_deg(freq_hz, response) -> np.ndarray:
    """The phase of a complex `response` in degrees, unwrapped across frequency."""
    return unwrap_deg(freq_hz, np.degrees(np.angle(np.asarray(response))))


def log_axis(ax, which: str = "x") -> None:
    """A log scale on `ax`'s `which` axis ("x" or "y") with a plain label (0.2, 1, 50) at
    every 1-2-5 step, so that even a short range carries several labels."""
    import matplotlib.ticker as mticker

    axis = ax.xaxis if which == "x" else ax.yaxis
    (ax.set_xscale if which == "x" else ax.set_yscale)("log")
    axis.set_major_locator(mticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    axis.set_major_formatter(mticker.FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_locator(mticker.LogLocator(base=10, subs=tuple(range(1, 10))))
    axis.set_minor_formatter(mticker.NullFormatter())


def frequency_axis(ax, freq_hz, *, label: bool = True) -> None:
    """A log axis in Hz over `freq_hz`'s range, a plain label at every 1-2-5 step."""
    f = np.asarray(freq_hz, dtype=float)
    f = f[np.isfinite(f) & (f > 0)]
    log_axis(ax, "x")
    if f.size:
        lo, hi = f.min() / 1.15, f.max() * 1.15
        ax.set_xlim(lo, hi)
    if label:
        ax.set_xlabel("frequency (Hz)")


def bode_axes(plt, *, figsize=(7.6, 5.6), title: str = ""):
    """A figure with gain (dB) above phase (deg), sharing the frequency axis."""
    fig, (ax_g, ax_p) = plt.subplots(2, 1, figsize=figsize, sharex=True, layout="constrained")
    ax_g.set_ylabel("gain (dB)")
    ax_p.set_ylabel("phase (deg, negative = lag)")
    if title:
        ax_g.set_title(title)
    return fig, (ax_g, ax_p)


def plot_curve(axes, freq_hz, response, *, data_hz=None, label: str = "", **style_kw):
    """A model's complex `response` on Bode `axes` (gain, phase); solid over `data_hz`'s
    range, dashed beyond it. Returns the unwrapped phase (deg) at `freq_hz`."""
    ax_g, ax_p = axes
    f = np.asarray(freq_hz, dtype=float)
    g, p = gain_db(np.abs(np.asarray(response))), phase_deg(f, response)
    style_kw.setdefault("lw", 1.6)
    inside = np.ones(f.shape, bool)
    if data_hz is not None:
        d = np.asarray(data_hz, dtype=float)
        inside = (f >= d.min() * (1 - 1e-9)) & (f <= d.max() * (1 + 1e-9))
    for ax, v in ((ax_g, g), (ax_p, p)):
        (line,) = ax.plot(np.where(inside, f, np.nan), np.where(inside, v, np.nan), **style_kw)
        if label and ax is ax_g:
            line.set_label(label)
        if not inside.all():
            outside_kw = dict(style_kw, ls="--", lw=max(0.8, style_kw["lw"] * 0.7))
            outside_kw["color"] = line.get_color()
            # Draw each run outside the range, joined to the solid part at its ends.
            edge = np.zeros(f.shape, bool)
            edge[:-1] |= ~inside[:-1] & inside[1:] | inside[:-1] & ~inside[1:]
            edge[1:] |= ~inside[1:] & inside[:-1] | inside[1:] & ~inside[:-1]
            keep = ~inside | edge
            (beyond,) = ax.plot(np.where(keep, f, np.nan), np.where(keep, v, np.nan), **outside_kw)
            beyond.set_gid(BEYOND_GID)  # not part of the range the axis limits follow
    return p


def plot_points(axes, freq_hz, gain, phase, *, label: str = "", near_deg=None, **style_kw):
    """Measured or simulated points (linear `gain`, `phase` in deg) on Bode `axes`; the phases
    are unwrapped across frequency, or moved next to `near_deg` (see `unwrap_deg`)."""
    ax_g, ax_p = axes
    style_kw.setdefault("marker", "o")
    style_kw.setdefault("ms", 5)
    (pt,) = ax_g.plot(freq_hz, gain_db(gain), ls="none", label=label or None, **style_kw)
    ph = unwrap_deg(freq_hz, phase, near_deg=near_deg)
    ax_p.plot(freq_hz, ph, ls="none", **dict(style_kw, color=pt.get_color()))
    return ph


def clip_outliers(ax, *, pad: float = 0.08, whisker: float = 3.0, unit: str = "") -> int:
    """Limit `ax`'s y range to the bulk of its data (quartiles +- `whisker` IQR) and redraw
    the points outside at the edge as triangles, with a note; returns how many were clipped.

    Lines are clipped by the limits too (their off-axis part is not drawn); dashed curves
    beyond the data's frequencies do not set the limits."""
    lines = [ln for ln in ax.get_lines() if np.size(ln.get_ydata()) and ln.get_gid() != BEYOND_GID]
    ys = [np.asarray(ln.get_ydata(), dtype=float) for ln in lines]
    allv = np.concatenate([y[np.isfinite(y)] for y in ys]) if ys else np.array([])
    if allv.size < 4:
        return 0
    q1, q3 = np.percentile(allv, [25, 75])
    iqr = max(q3 - q1, 1e-9 * max(1.0, abs(q3)))
    lo_b, hi_b = q1 - whisker * iqr, q3 + whisker * iqr
    inside = allv[(allv >= lo_b) & (allv <= hi_b)]
    lo, hi = inside.min(), inside.max()
    span = max(hi - lo, 1e-9)
    lo, hi = lo - pad * span, hi + pad * span
    clipped: dict[str, list[float]] = {}
    for ln, y in zip(lines, ys):
        x = np.asarray(ln.get_xdata(), dtype=float)
        out_hi, out_lo = np.isfinite(y) & (y > hi), np.isfinite(y) & (y < lo)
        if ln.get_linestyle() in ("None", "none", "") and (out_hi.any() or out_lo.any()):
            name = ln.get_label() if not str(ln.get_label()).startswith("_") else "points"
            for sel, edge, marker in ((out_hi, hi, "^"), (out_lo, lo, "v")):
                if sel.any():
                    ax.plot(
                        x[sel],
                        np.full(sel.sum(), edge),
                        marker,
                        color=ln.get_color(),
                        ms=7,
                        mfc="none",
                        clip_on=False,
                        zorder=5,
                    )
                    clipped.setdefault(name, []).extend(y[sel].tolist())
    ax.set_ylim(lo, hi)
    if clipped:
        notes = [
            f"{name}: {len(v)} point(s) off scale (to {max(v, key=abs):.3g}{unit})"
            for name, v in clipped.items()
        ]
        ax.text(
            0.01,
            0.02,
            "\n".join(notes) + ", drawn at the edge as open triangles",
            transform=ax.transAxes,
            fontsize=7,
            color="0.25",
            va="bottom",
        )
    return sum(len(v) for v in clipped.values())


def legend_beside(ax, *, note: str | None = None, title: str | None = None, **kw):
    """The legend to the right of `ax`, outside the data; `note` adds a line of text to it."""
    handles, labels = ax.get_legend_handles_labels()
    if note:
        handles.append(ax.plot([], [], " ")[0])
        labels.append(note)
    if not handles:
        return None
    return ax.legend(
        handles,
        labels,
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        borderaxespad=0.0,
        title=title,
        **kw,
    )


def bode_figure(
    curves: Sequence,
    points: Sequence,
    path,
    *,
    title: str = "",
    data_hz=None,
    figsize=(8.4, 5.6),
) -> pathlib.Path:
    """A Bode plot written to `path` (returns the path), or returned as a matplotlib figure
    if `path` is None (for `html`: the docs' pages draw it so).

    `curves`: `(label, freq_hz, complex response, style dict)` drawn as lines, solid over
    `data_hz`'s range (default: the points' frequencies) and dashed beyond; `points`:
    `(label, freq_hz, gain, phase_deg, style dict)` drawn as markers, each phase moved by
    whole turns next to the first curve's (unwrapped) phase where that curve covers the
    points, else unwrapped across frequency. Off-scale points are clipped with a note.
    """
    if data_hz is None and points:
        data_hz = np.concatenate([np.ravel(np.asarray(p[1], dtype=float)) for p in points])
    with style() as plt:
        fig, axes = bode_axes(plt, figsize=figsize, title=title)
        ref = None
        allf = [np.asarray(c[1], dtype=float) for c in curves] + [
            np.asarray(p[1], dtype=float) for p in points
        ]
        for k, (label, f, h, kw) in enumerate(curves):
            phase = plot_curve(axes, f, h, data_hz=data_hz, label=label, **kw)
            if k == 0:
                ref = (np.asarray(f, dtype=float), phase)
        for label, f, gain, phase, kw in points:
            f = np.asarray(f, dtype=float)
            near = None
            if ref is not None and ref[0].min() <= f.min() and f.max() <= ref[0].max():
                near = np.interp(np.log(f), np.log(ref[0]), ref[1])
            # Next to the curve point by point where it covers them (robust to noisy data),
            # else continuous across frequency.
            ph = unwrap_deg(f, phase, near_deg=near)
            plot_points(axes, f, gain, ph, label=label, near_deg=ph, **kw)
        frequency_axis(axes[1], np.concatenate([a.ravel() for a in allf]))
        clip_outliers(axes[0], unit=" dB")
        clip_outliers(axes[1], unit=" deg")
        beyond = data_hz is not None and any(
            np.min(c[1]) < np.min(data_hz) * (1 - 1e-9) or np.max(c[1]) > np.max(data_hz) * 1.0001
            for c in curves
        )
        legend_beside(axes[0], note=BEYOND_DATA if beyond else None)
        return fig if path is None else save(fig, path)
