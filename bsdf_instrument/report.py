"""Run report plots (PNG, matplotlib Agg through ``Figure`` objects, no pyplot global state).

* ``bsdf.png``: BSDF against θs for each incidence, with 1σ error bars and the twin's true BSDF
  when the points carry it;
* ``orientation_error.png``: the sample orientation error per calibration iteration (per S0
  axis, the RMS of the components about S0's axes — the console's number — and the RMS of the
  geodesic angles, √3 × larger) and per field the geodesic angle before/after compensation;
* ``error_map.png``: the predicted relative BSDF error over (θi, θs) for a given angle error, like
  the paper's Fig. 5 (eq. 5, RSS, Lambertian, by default); the title names the statistic.

The statistics and their names: :mod:`bsdf_instrument.orientation_stats`.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter, NullLocator

from .orientation_stats import COMPONENT_RMS, GEODESIC, GEODESIC_RMS, component_rms, geodesic_rms
from .store import RunStore, confined, write_run_file

ARCSEC = math.pi / 180 / 3600
RelError = Callable[[np.ndarray, np.ndarray, float, float], np.ndarray]


def _png(fig: Figure) -> bytes:
    png = io.BytesIO()
    # zlib level 1: a third of the default's encoding time, files ~30 % larger
    fig.savefig(png, format="png", dpi=100, pil_kwargs={"compress_level": 1})
    return png.getvalue()


def _save(fig: Figure, path: Path) -> Path:
    return write_run_file(path, _png(fig))


#: at most this many incidence panels per figure and φs series per panel, whatever the run size:
#: the rest is named on the figure and the summary page (the hemisphere map shows every φs)
MAX_PANELS = 12
MAX_SERIES = 8
#: one colour and one marker per series of a panel (no two alike): tab10 without grey/olive
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2",
           "#17becf")
MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
#: angles are grouped at this resolution (deg): commanded grid angles, stored with float noise
_DECIMALS = 3
#: |φs − φi| this far (deg) from 0° and 180° makes the data out of plane (the hemisphere map)
OUT_OF_PLANE_DEG = 0.5


@dataclass(frozen=True)
class Series:
    """One φs series of a panel: the row indices into the point arrays, sorted by θs."""

    phi_s_deg: float
    rows: np.ndarray


@dataclass(frozen=True)
class Panel:
    """One incidence (θi, φi) and its series; ``phi_s_left_out``: φs values not drawn."""

    theta_i_deg: float
    phi_i_deg: float
    series: tuple[Series, ...]
    phi_s_left_out: tuple[float, ...]


@dataclass(frozen=True)
class Selection:
    """What the BSDF figures show of a run: capped panels and series, and what was left out.

    ``left_out``: the incidences (θi, φi) without a panel; ``non_positive``: points with
    BSDF ≤ 0 (or not finite), which a log axis cannot show; ``shown``/``total``: points."""

    panels: tuple[Panel, ...]
    left_out: tuple[tuple[float, float], ...]
    non_positive: int
    shown: int
    total: int
    out_of_plane: bool

    def notes(self) -> list[str]:
        """One sentence per thing left out, for the figure and the page."""
        out = []
        if self.left_out:
            shown = ", ".join(f"{t:g}°/{p:g}°" for t, p in self.left_out[:20])
            more = f" and {len(self.left_out) - 20} more" if len(self.left_out) > 20 else ""
            out.append(f"{len(self.left_out)} of {len(self.left_out) + len(self.panels)} "
                       f"incidences have no panel (at most {MAX_PANELS}, evenly spread in θi, "
                       f"φi): θi/φi = {shown}{more}")
        cut = [(p, len(p.phi_s_left_out)) for p in self.panels if p.phi_s_left_out]
        if cut:
            out.append(f"{sum(n for _, n in cut)} φs series in {len(cut)} panels not drawn "
                       f"(at most {MAX_SERIES} per panel, evenly spread in φs)"
                       + ("; the hemisphere map shows them" if self.out_of_plane else ""))
        if self.non_positive:
            out.append(f"{self.non_positive} points with BSDF ≤ 0 are not on the log axes")
        return out


def _evenly(n: int, k: int) -> np.ndarray:
    """Indices of ``min(n, k)`` items evenly spread over ``n`` sorted ones, both ends kept."""
    if n <= k:
        return np.arange(n)
    return np.unique(np.round(np.linspace(0, n - 1, k)).astype(int))


def _deg(rad: np.ndarray, wrap: bool = False) -> np.ndarray:
    """Degrees at the grouping resolution; ``wrap``: azimuths in [0, 360)."""
    d = np.round(np.degrees(rad), _DECIMALS) + 0.0
    return d % 360.0 if wrap else d


def select(arr: dict[str, np.ndarray], max_panels: int = MAX_PANELS,
           max_series: int = MAX_SERIES) -> Selection:
    """Group the points (arrays of :meth:`RunStore.point_arrays`) into incidence panels and φs
    series, capped, all in numpy (no Python per point)."""
    n = int(arr["bsdf"].size)
    ti, pi = _deg(arr["theta_i"]), _deg(arr["phi_i"], wrap=True)
    ps, ts = _deg(arr["phi_s"], wrap=True), arr["theta_s"]
    good = np.isfinite(arr["bsdf"]) & (arr["bsdf"] > 0)
    rel = np.abs((ps - pi + 180.0) % 360.0 - 180.0)  # |φs − φi| folded to [0, 180]
    off = np.minimum(rel, 180.0 - rel) > OUT_OF_PLANE_DEG
    # one int64 key per incidence: np.unique on it sorts once (axis=0 on pairs is slower)
    scale = 10**_DECIMALS
    key = np.round(ti * scale).astype(np.int64) * (400 * scale) + np.round(pi * scale).astype(
        np.int64)
    keys, first, inv = np.unique(key, return_index=True, return_inverse=True)
    inc = np.column_stack([ti[first], pi[first]]) if keys.size else np.empty((0, 2))
    inv = inv.reshape(-1)
    keep = _evenly(len(inc), max_panels)
    panels = []
    shown = 0
    for k in keep:
        rows = np.flatnonzero((inv == k) & good)
        values, sinv = np.unique(ps[rows], return_inverse=True)
        chosen = _evenly(len(values), max_series)
        series = []
        for j in chosen:
            r = rows[sinv.reshape(-1) == j]
            r = r[np.argsort(ts[r], kind="stable")]
            series.append(Series(float(values[j]), r))
            shown += r.size
        left = np.setdiff1d(np.arange(len(values)), chosen)
        panels.append(Panel(float(inc[k, 0]), float(inc[k, 1]), tuple(series),
                            tuple(float(values[j]) for j in left)))
    dropped = np.setdiff1d(np.arange(len(inc)), keep)
    return Selection(tuple(panels), tuple((float(inc[k, 0]), float(inc[k, 1])) for k in dropped),
                     int(n - good.sum()), shown, n, bool(np.any(off & good)))


def _grid(n: int) -> tuple[int, int]:
    cols = 1 if n <= 1 else 2 if n <= 4 else 3
    return max(1, math.ceil(n / cols)), cols


#: the panel layout in inches: each cell holds one axes and, to its right, its legend. Placed by
#: hand (no constrained layout: it measures every tick label again and again — most of the
#: report's time on a many-panel figure)
_CELL_W, _CELL_H, _AX_LEFT, _AX_BOTTOM, _AX_W, _AX_H = 6.0, 3.3, 0.8, 0.55, 3.55, 2.35
_TOP = 0.35  # the suptitle's line


def _panel_axes(fig: Figure, n: int, cell_w: float = _CELL_W, cell_h: float = _CELL_H,
                ax_w: float = _AX_W, ax_h: float = _AX_H, extra_top: float = 0.0,
                extra_right: float = 0.0) -> list[Any]:
    """``n`` axes in a grid of cells (at least one), placed in inches; sizes the figure."""
    rows, cols = _grid(n)
    width, height = cols * cell_w + extra_right, rows * cell_h + _TOP + extra_top
    fig.set_size_inches(width, height)
    axes = []
    for k in range(max(n, 1)):
        r, c = divmod(k, cols)
        x0 = c * cell_w + _AX_LEFT
        y0 = height - _TOP - extra_top - (r + 1) * cell_h + _AX_BOTTOM
        axes.append(fig.add_axes((x0 / width, y0 / height, ax_w / width, ax_h / height)))
    return axes


def _plain_log_ticks(ax: Any) -> None:
    """Log-axis tick labels as plain numbers (``0.312``, ``1e-05``): no mathtext to typeset, and
    readable when the data span less than a decade (then the minor ticks are labelled)."""
    fmt = FuncFormatter(lambda v, _pos: f"{v:.4g}")
    ax.yaxis.set_major_formatter(fmt)
    lo, hi = ax.get_ylim()
    if lo > 0 and hi / lo < 10:
        ax.yaxis.set_minor_formatter(fmt)
        ax.yaxis.set_minor_locator(LogLocator(subs=(1.0, 2.0, 5.0)) if hi / lo > 3 else
                                   MaxNLocator(5))
    else:  # every tick is an object to build and draw: minor ticks only where labelled
        ax.yaxis.set_major_locator(LogLocator(numticks=8))
        ax.yaxis.set_minor_locator(NullLocator())


def _shared_series(sel: Selection) -> bool:
    """True when every panel has the same φs series (then one legend serves them all)."""
    keys = {(tuple(x.phi_s_deg for x in p.series), len(p.phi_s_left_out)) for p in sel.panels}
    return len(keys) == 1


def bsdf_figure(arr: dict[str, np.ndarray], sel: Selection, title: str = "") -> Figure:
    """One panel per incidence: BSDF (log) against θs, one series per φs, each with its own
    colour and marker, 1σ error bars (one collection per panel), the twin's true BSDF dashed.
    The legend is right of the axes: one for the figure when every panel has the same series
    (same φs, same style), else one per panel."""
    notes = sel.notes()
    shared = _shared_series(sel) and len(sel.panels) > 1
    fig = Figure()
    axes = _panel_axes(fig, len(sel.panels), cell_w=4.7 if shared else _CELL_W,
                       extra_top=0.16 * len(notes), extra_right=1.7 if shared else 0.0)
    ts_deg, y, dy, truth = (np.degrees(arr["theta_s"]), arr["bsdf"], arr["bsdf_std"],
                            arr["true_bsdf"])
    for ax, panel in zip(axes, sel.panels, strict=False):
        has_truth = False
        for k, s in enumerate(panel.series):
            x, v, e = ts_deg[s.rows], y[s.rows], np.nan_to_num(dy[s.rows])
            low = v - np.minimum(e, 0.9 * v)  # a log axis cannot show a bar below zero
            colour, marker = COLOURS[k], MARKERS[k]
            # the series' 1σ bars as one path broken by NaN: one transform for all of them
            # (a collection transforms every segment on its own on a log axis)
            nan = np.full_like(x, np.nan)
            ax.plot(np.column_stack([x, x, nan]).ravel(),
                    np.column_stack([low, v + e, nan]).ravel(), "-", color=colour, lw=0.8,
                    zorder=2, label="_1σ")
            ax.plot(x, v, linestyle="none", marker=marker, color=colour, ms=4, alpha=0.9,
                    label=f"φs = {s.phi_s_deg:g}°", zorder=3)
            t = truth[s.rows]
            if t.size and np.all(np.isfinite(t) & (t > 0)):
                ax.plot(x, t, "--", color=colour, lw=0.8, zorder=1)
                has_truth = True
        if has_truth:
            ax.plot([], [], "k--", lw=0.8, label="true BSDF (twin)")
        ax.set_yscale("log")
        ax.set_xlabel("θs (deg)")
        ax.set_ylabel("BSDF (sr⁻¹), 1σ bars")
        # a title at a given height: matplotlib then skips measuring the axes to place it
        ax.set_title(f"θi = {panel.theta_i_deg:g}°, φi = {panel.phi_i_deg:g}°", fontsize=10,
                     y=1.0, pad=4)
        ax.grid(True, which="both", alpha=0.25)
        if panel.series:
            _plain_log_ticks(ax)
            more = f" (+{len(panel.phi_s_left_out)} not drawn)" if panel.phi_s_left_out else ""
            if not shared:
                ax.legend(loc="upper left", bbox_to_anchor=(1.03, 1.0), borderaxespad=0.0,
                          fontsize=7, title=f"series by φs{more}", title_fontsize=7)
        else:
            ax.text(0.5, 0.5, "no positive BSDF", ha="center", transform=ax.transAxes)
    if shared:
        p = sel.panels[0]
        more = f"\n(+{len(p.phi_s_left_out)} not drawn)" if p.phi_s_left_out else ""
        handles, labels = axes[0].get_legend_handles_labels()
        w, h = fig.get_figwidth(), fig.get_figheight()
        fig.legend(handles, labels, loc="upper left", fontsize=8, title_fontsize=8,
                   title=f"series by φs,\nevery panel{more}",
                   bbox_to_anchor=((w - 1.6) / w, 1.0 - (_TOP + 0.16 * len(notes)) / h))
    if not sel.panels:
        axes[0].text(0.5, 0.5, "no points", ha="center", transform=axes[0].transAxes)
        axes[0].set_xlabel("θs (deg)")
        axes[0].set_ylabel("BSDF (sr⁻¹)")
    fig.suptitle((title or "BSDF against scatter angle") + "".join(f"\n{n}" for n in notes),
                 fontsize=10 if not notes else 8, y=1.0 - 0.08 / fig.get_figheight(),
                 va="top")
    return fig


def plot_bsdf(arr: dict[str, np.ndarray], path: Path, title: str = "",
              sel: Selection | None = None) -> Path:
    """Write :func:`bsdf_figure` of the point arrays (:meth:`RunStore.point_arrays`)."""
    return _save(bsdf_figure(arr, sel or select(arr), title), path)


#: the hemisphere map's rings (θs, deg) and spokes (φs, deg)
_RINGS = (30.0, 60.0, 90.0)
_SPOKES = tuple(range(0, 360, 45))


#: above this many points in a panel the hemisphere map bins them (fixed cost) instead of
#: drawing a marker each
HEMISPHERE_SCATTER_MAX = 3000
HEMISPHERE_BINS = 80


def _binned(x: np.ndarray, y: np.ndarray, v: np.ndarray, bins: int = HEMISPHERE_BINS
            ) -> np.ndarray:
    """(bins, bins) geometric mean of positive ``v`` per cell of [-1, 1]², NaN where empty."""
    ix = np.clip(((x + 1.0) * 0.5 * bins).astype(int), 0, bins - 1)
    iy = np.clip(((y + 1.0) * 0.5 * bins).astype(int), 0, bins - 1)
    cell = iy * bins + ix
    n = np.bincount(cell, minlength=bins * bins)
    total = np.bincount(cell, weights=np.log(v), minlength=bins * bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.exp(total / n)
    mean[n == 0] = np.nan
    return mean.reshape(bins, bins)


def hemisphere_figure(arr: dict[str, np.ndarray], sel: Selection, title: str = "") -> Figure:
    """Per incidence, the BSDF over the projected hemisphere: x = sin θs cos φs,
    y = sin θs sin φs (the view from above the sample, φs from +X), colour log BSDF on one scale
    for all panels; + marks the specular direction. Plain axes with drawn rings and spokes (a
    polar projection costs several times more to draw); a panel of more than
    :data:`HEMISPHERE_SCATTER_MAX` points is binned on a fixed grid (bounded time)."""
    n = len(sel.panels)
    fig = Figure()
    side = 3.0
    axes = _panel_axes(fig, n, cell_w=3.9, cell_h=3.75, ax_w=side, ax_h=side,
                       extra_right=1.1)
    ti, pi = _deg(arr["theta_i"]), _deg(arr["phi_i"], wrap=True)
    y = arr["bsdf"]
    good = np.isfinite(y) & (y > 0)
    vmin, vmax = (float(y[good].min()), float(y[good].max())) if good.any() else (1.0, 10.0)
    if not vmax > vmin:
        vmin, vmax = vmin / 1.5, vmax * 1.5
    norm = LogNorm(vmin, vmax)
    u = np.linspace(0.0, 2 * math.pi, 181)
    rings = [np.column_stack([math.sin(math.radians(t)) * np.cos(u),
                              math.sin(math.radians(t)) * np.sin(u)]) for t in _RINGS]
    spokes = [np.array([[0.0, 0.0], [math.cos(math.radians(a)), math.sin(math.radians(a))]])
              for a in _SPOKES]
    sc = None
    for ax, panel in zip(axes, sel.panels, strict=False):
        r = np.flatnonzero(good & (ti == panel.theta_i_deg) & (pi == panel.phi_i_deg))
        rho, ph = np.sin(arr["theta_s"][r]), arr["phi_s"][r]
        ax.add_collection(LineCollection(rings + spokes, colors="0.75", linewidths=0.6,
                                         zorder=0))
        px, py = rho * np.cos(ph), rho * np.sin(ph)
        if r.size <= HEMISPHERE_SCATTER_MAX:
            sc = ax.scatter(px, py, c=y[r], norm=norm, cmap="viridis", s=14,
                            edgecolors="none")
        else:  # dense: the geometric mean per pixel of a fixed grid, whatever the point count
            sc = ax.imshow(_binned(px, py, y[r]), extent=(-1, 1, -1, 1), origin="lower",
                           norm=norm, cmap="viridis", interpolation="nearest", zorder=1)
        spec_r = math.sin(math.radians(panel.theta_i_deg))
        spec_a = math.radians(panel.phi_i_deg + 180.0)
        ax.plot([spec_r * math.cos(spec_a)], [spec_r * math.sin(spec_a)], "+", color="k",
                ms=9)
        lab = math.radians(292.5)  # ring labels between two spokes
        for t in _RINGS:
            ax.text(math.sin(math.radians(t)) * math.cos(lab), math.sin(math.radians(t))
                    * math.sin(lab), f"θs {t:g}°", fontsize=6, color="0.4", ha="center")
        for a in _SPOKES:
            ax.text(1.1 * math.cos(math.radians(a)), 1.1 * math.sin(math.radians(a)),
                    f"φs {a}°", fontsize=6, ha="center", va="center", color="0.4")
        ax.set_xlim(-1.22, 1.22)
        ax.set_ylim(-1.22, 1.22)
        ax.set_aspect("equal")
        ax.set_axis_off()
        ax.set_title(f"θi = {panel.theta_i_deg:g}°, φi = {panel.phi_i_deg:g}°", fontsize=9,
                     y=1.0, pad=4)
    if sc is not None:
        w = fig.get_figwidth()
        cax = fig.add_axes(((w - 0.95) / w, 0.15, 0.18 / w, 0.7))
        cb = fig.colorbar(sc, cax=cax, label="BSDF (sr⁻¹)")
        cb.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:.4g}"))
        cb.ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _pos: f"{v:.4g}")
                                        if vmax / vmin < 10 else NullFormatter())
    fig.suptitle(title or "BSDF over the projected hemisphere (radius sin θs, rings θs = "
                 "30/60/90°, angle φs; + specular)", fontsize=9,
                 y=1.0 - 0.08 / fig.get_figheight(), va="top")
    return fig


def _iteration_errors(it: dict[str, Any]) -> np.ndarray:
    e = it.get("orientation_error", it.get("orientation_error_rad"))
    return np.atleast_1d(np.asarray(e if e is not None else [], float))


def plot_orientation_error(iterations: Sequence[dict[str, Any]], path: Path) -> Path:
    """Orientation error per calibration iteration (iteration 0 = before compensation).

    Each iteration holds ``orientation_error``: (K, 3) rad on the S0 axes (or (K,) magnitudes).
    """
    return _save(orientation_error_figure(iterations), path)


def orientation_error_figure(iterations: Sequence[dict[str, Any]]) -> Figure:
    """The figure of :func:`plot_orientation_error`, every series labelled with its statistic."""
    fig = Figure(figsize=(10, 4.2))
    fig.subplots_adjust(left=0.075, right=0.985, bottom=0.12, top=0.92, wspace=0.25)
    ax1, ax2 = fig.subplots(1, 2)
    errs = [_iteration_errors(it) for it in iterations]
    ks = [int(it.get("iteration", i)) for i, it in enumerate(iterations)]
    if errs and errs[0].ndim == 2 and errs[0].shape[-1] == 3:
        for c, name in enumerate("XYZ"):
            rms = [math.sqrt(np.mean(e[:, c] ** 2)) / ARCSEC for e in errs]
            ax1.plot(ks, rms, "o-", lw=0.8, ms=3, label=f"about S0 {name}")
        ax1.plot(ks, [component_rms(e) / ARCSEC for e in errs], "kD-", label=COMPONENT_RMS.label)
        ax1.plot(ks, [geodesic_rms(e) / ARCSEC for e in errs], "ks--", label=GEODESIC_RMS.label)
        mags = [np.linalg.norm(e, axis=1) / ARCSEC for e in errs]
    else:
        mags = [np.abs(e) / ARCSEC for e in errs]
        ax1.plot(ks, [math.sqrt(np.mean(m**2)) for m in mags], "ks--", label=GEODESIC_RMS.label)
    if mags:
        idx = np.arange(mags[0].size)
        ax2.bar(idx - 0.2, mags[0], 0.4, label=f"before (iteration {ks[0]})")
        ax2.bar(idx + 0.2, mags[-1], 0.4, label=f"after (iteration {ks[-1]})")
        if np.all(np.concatenate(mags) > 0):
            ax1.set_yscale("log")
            ax2.set_yscale("log")
            for ax in (ax1, ax2):
                ax.autoscale_view()
                _plain_log_ticks(ax)
        ax1.legend(fontsize=8)
        ax2.legend(fontsize=8)
    ax1.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax1.set_xlabel("iteration")
    ax1.set_ylabel("orientation error (arcsec)")
    ax1.set_title("calibration: error per iteration")
    ax2.set_xlabel("calibration field")
    ax2.set_ylabel(f"{GEODESIC.label} (arcsec)")
    ax2.set_title("before / after compensation")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
    return fig


def _lambertian(theta_i: np.ndarray, theta_s: np.ndarray, d_i: float, d_s: float) -> np.ndarray:
    from bsdf_instrument.error_model import lambertian_relative_error

    return np.asarray(lambertian_relative_error(theta_i, theta_s, d_i, d_s, combine="rss"))


def plot_error_map(path: Path, angle_error_rad: float, rel_error: RelError | None = None,
                   max_deg: float = 85.0, title: str = "") -> Path:
    """Write :func:`error_map_figure`."""
    return _save(error_map_figure(angle_error_rad, rel_error, max_deg, title), path)


def error_map_figure(angle_error_rad: float, rel_error: RelError | None = None,
                     max_deg: float = 85.0, title: str = "") -> Figure:
    """Predicted relative BSDF error (%) over (θi, θs) for one angle error on both angles.

    ``rel_error(theta_i, theta_s, d_theta_i, d_theta_s)`` → fraction; default eq. 5 (RSS).
    """
    fn = rel_error or _lambertian
    t = np.radians(np.linspace(0.0, max_deg, 171))
    TI, TS = np.meshgrid(t, t, indexing="ij")
    err = 100.0 * np.asarray(fn(TI, TS, angle_error_rad, angle_error_rad), float)
    fig = Figure(figsize=(6.4, 5.2))
    fig.subplots_adjust(left=0.11, right=0.88, bottom=0.1, top=0.89)
    ax = fig.add_subplot()
    top = float(np.nanmax(err))
    if not top > 0:
        top = 1e-12
    floor = top * 1e-3
    levels = np.geomspace(floor, top, 16)
    cs = ax.contourf(np.degrees(TS), np.degrees(TI), np.clip(err, floor, top), levels=levels,
                     norm=LogNorm(floor, top), cmap="viridis")
    nice = [m * 10.0**k for k in range(-6, 3) for m in (1, 2, 5) if floor < m * 10.0**k < top]
    if nice:
        lines = ax.contour(np.degrees(TS), np.degrees(TI), err, levels=nice, colors="w",
                           linewidths=0.7)
        ax.clabel(lines, fmt="%g %%", fontsize=7)
    fig.colorbar(cs, ax=ax, label="relative BSDF error (%)", format="%.2g")
    ax.set_xlabel("θs (deg)")
    ax.set_ylabel("θi (deg)")
    ax.set_title(title or f"predicted BSDF error for {angle_error_rad / ARCSEC:.0f}\" on θi and θs",
                 fontsize=10)
    return fig


def _angle_error(store: RunStore, calibration: Any) -> tuple[float | None, str]:
    """The angle error for the map, and what it is: the final calibration iteration's
    :data:`COMPONENT_RMS` (the console's "after compensation", acquire's control error), else
    the RMS of the acquired points' estimated control errors, else metadata."""
    if calibration is not None and calibration[1]:
        e = _iteration_errors(calibration[1][-1])
        if e.ndim == 2 and e.size:
            return component_rms(e), f"{COMPONENT_RMS.label}, final calibration iteration"
        if e.size:
            # (K,) magnitudes: the geodesic angles themselves
            return (float(np.sqrt(np.mean(e**2))),
                    f"{GEODESIC_RMS.label}, final calibration iteration")
    errs = store.point_arrays("", ("orientation_error",))["orientation_error"]
    errs = errs[np.isfinite(errs)]
    if errs.size:
        return (float(np.sqrt(np.mean(np.square(errs)))),
                "RMS of the acquired points' estimated control errors")
    a = store.metadata.get("angle_error_arcsec")
    if isinstance(a, int | float) and a > 0:
        return float(a) * ARCSEC, "metadata angle_error_arcsec"
    return None, ""


def _point_budget(store: RunStore, arr: dict[str, np.ndarray]
                  ) -> tuple[list[tuple[str, ...]] | None, str]:
    """The budget table of the acquire point whose relative u(BSDF) is the median (a typical
    point, not the best or the worst), and the sentence above it."""
    from .report_page import point_budget_rows

    rel = arr["bsdf_std"] / np.abs(arr["bsdf"])
    good = np.flatnonzero(np.isfinite(rel))
    if not good.size:
        return None, "No acquired point: no budget."
    k = int(good[np.argsort(rel[good])[(good.size - 1) // 2]])
    phase = "acquire"
    p = store.point(phase, int(arr["field_index"][k]))
    if p is None or p.budget is None:
        return None, ("The points of this run were stored without their budget (a store "
                      "written before the budget was stored): u(BSDF) alone.")
    d = math.degrees
    return point_budget_rows(p), (
        f"Point {p.field_index} of {phase} (θi {d(p.theta_i):.4g}°, φi {d(p.phi_i):.4g}°, θs "
        f"{d(p.theta_s):.4g}°, φs {d(p.phi_s):.4g}°; BSDF {p.bsdf:.5g} sr⁻¹), the median "
        "relative u(BSDF) of the run: eq. 1's inputs, uncorrelated, combined by root-sum-"
        "square (GUM); angle term: " + p.budget.angle_model + ". Every point's components "
        "are in the CSV export (u_* columns).")


REPORT_PAGE = "report.html"
#: the point columns the report reads (one query; fewer columns, fewer Python objects)
REPORT_COLUMNS = ("theta_i", "phi_i", "theta_s", "phi_s", "bsdf", "bsdf_std", "true_bsdf",
                  "field_index")


def write_report(run_dir: str | Path, rel_error: RelError | None = None, *,
                 out_dir: str | Path | None = None) -> list[Path]:
    """Write every plot the run has data for, and the summary page ``report.html`` (the plots
    inline), into ``out_dir`` (default ``run_dir/plots``); returns their paths, the page last.
    The run is only read (a read-only run folder works with another ``out_dir``);
    ``report_written`` is recorded where the store can be written."""
    from .report_page import Figure as PageFigure
    from .report_page import budget_rows, read_findings, render

    store = RunStore.open(run_dir, read_only=True)
    try:
        out: list[Path] = []
        figures: list[PageFigure] = []

        def emit(fig: Figure, name: str, caption: str) -> None:
            data = _png(fig)
            out.append(write_run_file(plots / name, data))
            figures.append(PageFigure(name, caption, data))

        # the run's plots/ may not lead out of the run folder (a link to another folder)
        plots = confined(store.run_dir, store.plots_dir.name) if out_dir is None \
            else Path(out_dir)
        arr = store.point_arrays("acquire", REPORT_COLUMNS)
        sel = select(arr)
        emit(bsdf_figure(arr, sel, title=f"run {store.run_id}: BSDF against θs per incidence"),
             "bsdf.png", "BSDF (log) against θs, one panel per incidence (θi, φi), one series "
             "per φs, 1σ error bars" + ("; dashed: the twin's true BSDF"
                                        if np.isfinite(arr["true_bsdf"]).any() else ""))
        if sel.out_of_plane and sel.panels:
            emit(hemisphere_figure(arr, sel), "bsdf_hemisphere.png",
                 "BSDF over the projected hemisphere per incidence (radius sin θs, angle φs, "
                 "colour log BSDF); + the specular direction")
        calibration = store.load_calibration()
        if calibration is not None and calibration[1]:
            emit(orientation_error_figure(calibration[1]), "orientation_error.png",
                 "sample orientation error per calibration iteration and per field, each "
                 f"statistic named ({COMPONENT_RMS.label}; {GEODESIC_RMS.label})")
        err, source = _angle_error(store, calibration)
        if err is not None and err > 0:
            emit(error_map_figure(err, rel_error, title=f"predicted BSDF error for "
                                  f"{err / ARCSEC:.1f}\" on θi and θs\n({source})"),
                 "error_map.png", "predicted relative BSDF error over (θi, θs), eq. 5 RSS, "
                 f"for {err / ARCSEC:.1f}\" ({source})")
            good = np.isfinite(arr["theta_i"])
            ti = float(np.degrees(arr["theta_i"][good].max())) if good.any() else 70.0
            ts = float(np.degrees(arr["theta_s"][good].max())) if good.any() else 70.0
            budget = budget_rows(err, source, ti, ts)
            note = ("The paper's budget (configuration 1 inputs: tracker 10 µm, SMR spacings "
                    "1/1/1/0.6 m, theodolite 3″) with this run's control error, at its largest "
                    "θi and θs (same as `bsdf-bench budget --control-error "
                    f"{err / ARCSEC:.2f} --theta-i {min(ti, 89):g} --theta-s {min(ts, 89):g}`).")
        else:
            budget, note = None, "No control error measured or recorded: no budget."
        point_rows, point_note = _point_budget(store, arr)
        page = render(run_id=store.run_id, status=store.status, metadata=store.metadata,
                      findings=read_findings(store.log_path), notes=sel.notes(),
                      budget=budget, budget_note=note, figures=figures,
                      point_budget=point_rows, point_note=point_note)
        out.append(write_run_file(plots / REPORT_PAGE, page.encode("utf-8")))
        if store.writable:
            store.record_event("report_written", files=[str(p) for p in out])
        return out
    finally:
        store.close()
