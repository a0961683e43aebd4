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
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from .orientation_stats import COMPONENT_RMS, GEODESIC, GEODESIC_RMS, component_rms, geodesic_rms
from .store import PointRecord, RunStore, confined, open_run_file

ARCSEC = math.pi / 180 / 3600
RelError = Callable[[np.ndarray, np.ndarray, float, float], np.ndarray]


def _save(fig: Figure, path: Path) -> Path:
    """Write the PNG, never through a link (:func:`~bsdf_instrument.store.open_run_file`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=110)
    with open_run_file(path) as f:
        f.write(png.getvalue())
    return path


def plot_bsdf(points: Sequence[PointRecord], path: Path, title: str = "") -> Path:
    """BSDF vs θs, one series per incidence (θi, φi) and scatter azimuth φs."""
    fig = Figure(figsize=(7.5, 4.8), layout="constrained")
    ax = fig.add_subplot()
    groups: dict[tuple[float, float, float], list[PointRecord]] = {}
    for p in points:
        key = (round(math.degrees(p.theta_i), 3), round(math.degrees(p.phi_i) % 360, 3),
               round(math.degrees(p.phi_s) % 360, 3))
        groups.setdefault(key, []).append(p)
    values = [p.bsdf for p in points if p.bsdf > 0]
    for (ti, pi, ps), pts in sorted(groups.items()):
        pts = sorted(pts, key=lambda q: q.theta_s)
        ts = np.degrees([q.theta_s for q in pts])
        line = ax.errorbar(ts, [q.bsdf for q in pts], yerr=[q.bsdf_std for q in pts], fmt="o",
                           ms=4, capsize=2, label=f"θi={ti:g}°, φi={pi:g}°, φs={ps:g}°")
        truth = [q.true_bsdf for q in pts]
        if all(t is not None for t in truth):
            ax.plot(ts, truth, "--", color=line[0].get_color(), lw=1)
    if any(p.true_bsdf is not None for p in points):
        ax.plot([], [], "k--", lw=1, label="true BSDF (twin)")
    if values and max(values) / min(values) > 100:
        ax.set_yscale("log")
    ax.set_xlabel("θs (deg)")
    ax.set_ylabel("BSDF (sr⁻¹)")
    ax.set_title(title or "BSDF against scatter angle")
    ax.grid(True, alpha=0.3)
    if groups:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no points", ha="center", transform=ax.transAxes)
    return _save(fig, path)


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
    fig = Figure(figsize=(10, 4.2), layout="constrained")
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
    """Predicted relative BSDF error (%) over (θi, θs) for one angle error on both angles.

    ``rel_error(theta_i, theta_s, d_theta_i, d_theta_s)`` → fraction; default eq. 5 (RSS).
    """
    fn = rel_error or _lambertian
    t = np.radians(np.linspace(0.0, max_deg, 171))
    TI, TS = np.meshgrid(t, t, indexing="ij")
    err = 100.0 * np.asarray(fn(TI, TS, angle_error_rad, angle_error_rad), float)
    fig = Figure(figsize=(6.4, 5.2), layout="constrained")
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
    return _save(fig, path)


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
    errs = [p.orientation_error for p in store.points(None) if p.orientation_error is not None]
    if errs:
        return (float(np.sqrt(np.mean(np.square(errs)))),
                "RMS of the acquired points' estimated control errors")
    a = store.metadata.get("angle_error_arcsec")
    if isinstance(a, int | float) and a > 0:
        return float(a) * ARCSEC, "metadata angle_error_arcsec"
    return None, ""


def write_report(run_dir: str | Path, rel_error: RelError | None = None, *,
                 out_dir: str | Path | None = None) -> list[Path]:
    """Write every plot the run has data for into ``out_dir`` (default ``run_dir/plots``);
    returns their paths. The run is only read (a read-only run folder works with another
    ``out_dir``); ``report_written`` is recorded where the store can be written."""
    store = RunStore.open(run_dir, read_only=True)
    try:
        out: list[Path] = []
        # the run's plots/ may not lead out of the run folder (a link to another folder)
        plots = confined(store.run_dir, store.plots_dir.name) if out_dir is None \
            else Path(out_dir)
        pts = [p for p in store.points(None) if p.phase.startswith("acquire")]
        out.append(plot_bsdf(pts, plots / "bsdf.png",
                             title=f"run {store.run_id}: BSDF against θs"))
        calibration = store.load_calibration()
        if calibration is not None and calibration[1]:
            out.append(plot_orientation_error(calibration[1], plots / "orientation_error.png"))
        err, source = _angle_error(store, calibration)
        if err is not None and err > 0:
            out.append(plot_error_map(
                plots / "error_map.png", err, rel_error,
                title=f"predicted BSDF error for {err / ARCSEC:.1f}\" on θi and θs\n({source})"))
        if store.writable:
            store.record_event("report_written", files=[str(p) for p in out])
        return out
    finally:
        store.close()
