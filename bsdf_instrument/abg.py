"""Harvey–Shack ABg fits of a run's BSDF, per incidence, and the files optical design tools take.

Model: BSDF = A / (B + |β − β0|^g), with β the projection of the scattered direction on the
sample plane (|β| = sin θs) and β0 that of the specular direction (|β0| = sin θi, opposite
azimuth). Fit per incidence (θi, φi) by :func:`scipy.optimize.least_squares` on
p = (ln A, ln B, g) (A, B stay positive) of the log residuals ln BSDF_meas − ln BSDF_model,
each divided by its relative standard uncertainty u(BSDF)/BSDF where the point stores one
(weighted), else unweighted. Covariance of p: (JᵀJ)⁻¹ at the solution, times the reduced χ² when
unweighted, times max(1, χ²_ν) when weighted (the stated u(BSDF) are kept unless the scatter
about the fit shows them too small: a Birge-ratio inflation, never a deflation). u(A) = A·u(ln A),
u(B) = B·u(ln B) (first order), k = 1; the correlations are in ``cov_log``.

A fit is refused (ConfigurationError naming the incidence and the reason) where the data cannot
constrain it: fewer than :data:`MIN_POINTS` points with a positive BSDF; |β − β0| spanning less
than :data:`MIN_DECADES` decade (g is then not fixed); a singular Jacobian, a parameter at its
bound, or u(ln A) or u(ln B) above :data:`MAX_LOG_U` (typically B with no point inside the flat
core |β − β0| ≲ B^(1/g)).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from drivers.errors import ConfigurationError

from .provenance import CLASSES, EXTRAPOLATED, Provenance, check_extrapolated, combine
from .store import PointRecord, RunStore

Arr = NDArray[np.float64]
MIN_POINTS = 6
MIN_DECADES = 1.0
#: largest accepted standard uncertainty of ln A and ln B (a factor e)
MAX_LOG_U = 1.0
G_BOUNDS = (0.0, 4.0)


def abg_value(a: float, b: float, g: float, x: ArrayLike) -> Arr:
    """A / (B + |x|^g)."""
    return a / (b + np.abs(np.asarray(x, float)) ** g)


def beta_distance(theta_i: ArrayLike, phi_i: ArrayLike, theta_s: ArrayLike, phi_s: ArrayLike
                  ) -> Arr:
    """|β − β0|: β = sin θs (cos φs, sin φs), β0 = sin θi (cos(φi+π), sin(φi+π)) (rad)."""
    ti, pi, ts, ps = (np.asarray(v, float) for v in (theta_i, phi_i, theta_s, phi_s))
    return np.hypot(np.sin(ts) * np.cos(ps) + np.sin(ti) * np.cos(pi),
                    np.sin(ts) * np.sin(ps) + np.sin(ti) * np.sin(pi))


def model_tis(a: float, b: float, g: float, theta_i: float, n_r: int = 400, n_psi: int = 360
              ) -> float:
    """TIS of the model at incidence θi: ∬ over the unit disc of BSDF d²β (cos θ dΩ = d²β)."""
    r = (np.arange(n_r) + 0.5) / n_r
    psi = (np.arange(n_psi) + 0.5) * 2 * math.pi / n_psi
    R, P = np.meshgrid(r, psi, indexing="ij")
    x = np.hypot(R * np.cos(P) + math.sin(theta_i), R * np.sin(P))
    return float(np.sum(abg_value(a, b, g, x) * R) * (1 / n_r) * (2 * math.pi / n_psi))


@dataclass(frozen=True)
class AbgFit:
    """One incidence's fit: parameters, standard uncertainties (k = 1), covariance of
    (ln A, ln B, g), residuals ln(meas/model) per point, χ²_ν and the model's TIS."""

    theta_i_deg: float
    phi_i_deg: float
    a_sr: float
    b: float
    g: float
    u_a_sr: float
    u_b: float
    u_g: float
    cov_log: tuple[tuple[float, ...], ...]
    n_points: int
    weighted: bool
    chi2_reduced: float
    rms_log_residual: float
    x_range: tuple[float, float]
    tis: float
    residuals_log: tuple[float, ...]


def _refuse(ti_deg: float, why: str, hint: str) -> ConfigurationError:
    return ConfigurationError(f"cannot fit ABg at θi={ti_deg:g}°: {why}", field="--format",
                              value="abg", hint=hint)


def fit_abg(theta_i: float, phi_i: float, theta_s: ArrayLike, phi_s: ArrayLike,
            bsdf: ArrayLike, u_bsdf: ArrayLike | None = None) -> AbgFit:
    """Fit one incidence (angles in rad); see the module docstring for the method and when it
    refuses."""
    ti_deg = math.degrees(theta_i)
    f = np.asarray(bsdf, float)
    x = beta_distance(theta_i, phi_i, theta_s, phi_s)
    keep = np.isfinite(f) & (f > 0) & np.isfinite(x)
    rel = None
    if u_bsdf is not None:
        u = np.asarray(u_bsdf, float)
        if np.all(np.isfinite(u[keep]) & (u[keep] > 0)):
            rel = u[keep] / f[keep]
    f, x = f[keep], x[keep]
    if f.size < MIN_POINTS:
        raise _refuse(ti_deg, f"{f.size} points with a positive BSDF, at least {MIN_POINTS} "
                      "needed for 3 parameters", "measure more scattered directions")
    xs = np.maximum(x, 1e-6)
    decades = math.log10(float(xs.max() / xs.min()))
    if decades < MIN_DECADES:
        raise _refuse(ti_deg, f"|β−β0| spans {decades:.2f} decade ({xs.min():.3g} to "
                      f"{xs.max():.3g}), g needs at least {MIN_DECADES:g}",
                      "measure nearer to and farther from the specular direction")
    w = np.ones_like(f) if rel is None else 1.0 / rel
    lf = np.log(f)

    def resid(p: Arr) -> Arr:
        return (lf - (p[0] - np.log(np.exp(p[1]) + xs ** p[2]))) * w

    # start: g from the tail's log-log slope, B from the core, A from the peak
    tail = xs > np.median(xs)
    slope = np.polyfit(np.log(xs[tail]), lf[tail], 1)[0] if np.sum(tail) >= 2 else -2.0
    g0 = float(np.clip(-slope, 0.2, 3.5))
    peak = float(np.exp(lf.max()))
    b0 = max(float(np.min(xs)) ** g0, 1e-8)
    p0 = np.array([math.log(peak * b0), math.log(b0), g0])
    lo, hi = np.array([-60.0, -40.0, G_BOUNDS[0]]), np.array([30.0, 20.0, G_BOUNDS[1]])
    sol = least_squares(resid, p0, bounds=(lo, hi), method="trf", x_scale="jac",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=2000)
    p, J = sol.x, sol.jac
    dof = f.size - 3
    chi2 = float(np.sum(sol.fun ** 2) / dof) if dof > 0 else math.inf
    at_bound = np.any(np.isclose(p, lo, atol=1e-6) | np.isclose(p, hi, atol=1e-6))
    try:
        cov = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = np.full((3, 3), np.inf)
    cov = cov * (chi2 if rel is None else max(1.0, chi2))
    diag = np.diag(cov)
    if at_bound or not sol.success or not np.all(np.isfinite(diag) & (diag >= 0)):
        raise _refuse(ti_deg, "the fit does not converge to an interior solution "
                      f"(A={math.exp(p[0]):.3g}, B={math.exp(p[1]):.3g}, g={p[2]:.3g})",
                      "the data may not follow ABg (export zemax or csv instead)")
    u = np.sqrt(diag)
    a, b, g = math.exp(p[0]), math.exp(p[1]), float(p[2])
    if u[1] > MAX_LOG_U or u[0] > MAX_LOG_U:
        core = b ** (1 / g) if g > 0 else float("nan")
        raise _refuse(ti_deg, f"B (and A/B, the BSDF at specular) is not constrained: "
                      f"u(ln B) = {u[1]:.2f}, u(ln A) = {u[0]:.2f}; {int(np.sum(xs < core))} "
                      f"points inside the flat core |β−β0| < B^(1/g) = {core:.3g}",
                      "measure nearer the specular direction")
    res = lf - np.log(abg_value(a, b, g, xs))
    return AbgFit(theta_i_deg=ti_deg, phi_i_deg=math.degrees(phi_i), a_sr=a, b=b, g=g,
                  u_a_sr=a * float(u[0]), u_b=b * float(u[1]), u_g=float(u[2]),
                  cov_log=tuple(tuple(float(v) for v in row) for row in cov),
                  n_points=int(f.size), weighted=rel is not None, chi2_reduced=chi2,
                  rms_log_residual=float(np.sqrt(np.mean(res ** 2))),
                  x_range=(float(xs.min()), float(xs.max())), tis=model_tis(a, b, g, theta_i),
                  residuals_log=tuple(float(v) for v in res))


def _incidences(points: list[PointRecord]) -> dict[tuple[float, float], list[PointRecord]]:
    groups: dict[tuple[float, float], list[PointRecord]] = {}
    for p in points:
        key = (round(math.degrees(p.theta_i), 6), round(math.degrees(p.phi_i) % 360.0, 6))
        groups.setdefault(key, []).append(p)
    return dict(sorted(groups.items()))


def _tis_provenance(fit: AbgFit, pts: list[PointRecord]) -> Provenance:
    """Shares of the fitted model's TIS over the measured, interpolated and extrapolated
    directions of its incidence (the exports' classes), the nodes being the fitted points."""
    from .exports import HemisphereInterpolant, _hemisphere_cells

    ti, pi = math.radians(fit.theta_i_deg), math.radians(fit.phi_i_deg)
    interp = HemisphereInterpolant([p.theta_s for p in pts], [p.phi_s - pi for p in pts],
                                   np.ones(len(pts)))
    T, P, wgt = _hemisphere_cells(90, 180)
    power = abg_value(fit.a_sr, fit.b, fit.g, beta_distance(ti, 0.0, T, P)) * wgt
    code = interp.classify(T, P)
    total = float(np.sum(power))
    shares = tuple(float(np.sum(power[code == k]) / total) for k in range(3))
    return Provenance("ABg model", (fit.n_points, 0, 0), shares,  # type: ignore[arg-type]
                      shares[EXTRAPOLATED], "fitted points")


def fit_run(points: list[PointRecord]) -> tuple[list[AbgFit], Provenance]:
    """One fit per incidence of ``points`` (weighted by u(BSDF) where every point stores one),
    and the provenance of the models' TIS."""
    if not points:
        raise ConfigurationError("no points to fit", field="points",
                                 hint="run an acquire phase first")
    fits, parts = [], []
    for (ti_deg, pi_deg), pts in _incidences(points).items():
        fit = replace(fit_abg(pts[0].theta_i, pts[0].phi_i, [p.theta_s for p in pts],
                              [p.phi_s for p in pts], [p.bsdf for p in pts],
                              [p.bsdf_std for p in pts]), theta_i_deg=ti_deg, phi_i_deg=pi_deg)
        fits.append(fit)
        parts.append((_tis_provenance(fit, pts), fit.tis))
    return fits, combine(parts, "ABg model", "fitted points")


# --- the files the tools take -----------------------------------------------------------------
def _head(name: str, tool: str, prov: Provenance) -> list[str]:
    return [f"# bsdf-instrument ABg fit of {name} for {tool}", "# BSDF = A / (B + |beta - "
            "beta0|^g), beta = projected scatter direction, beta0 = projected specular; A in "
            "1/sr; u = standard uncertainty (k = 1)", *(f"# {ln}" for ln in prov.lines())]


def _row(f: AbgFit) -> str:
    return (f"{f.theta_i_deg:g}\t{f.a_sr:.6g}\t{f.b:.6g}\t{f.g:.6g}\t{f.u_a_sr:.3g}\t"
            f"{f.u_b:.3g}\t{f.u_g:.3g}\t{f.tis:.4g}")


def opticstudio_text(name: str, wavelength_m: float | None, fits: list[AbgFit],
                     prov: Provenance) -> str:
    """An OpticStudio ABg data catalog entry (ABg Scatter Data Catalogs: Name, Wave in µm,
    up to 10 rows of Angle, A, B, g; linear in cos θi between rows, clamped outside). The
    catalog's on-disk syntax is not documented in the sources we found, so this is the entry
    to enter in that dialog, laid out as it shows it."""
    wave = 0.0 if not wavelength_m else wavelength_m * 1e6
    lines = _head(name, "OpticStudio (ABg data catalog entry, ABg Scatter Data Catalogs)", prov)
    if len(fits) > 10:
        lines.append(f"# {len(fits)} incidences: the catalog takes 10 rows per entry; use the "
                     "10 that span the design's incidences")
    lines += [f"Name\t{name}", f"Wave\t{wave:g}",
              "#Angle\tA\tB\tg\tu(A)\tu(B)\tu(g)\tTIS", *(_row(f) for f in fits)]
    return "\n".join(lines) + "\n"


def fred_text(name: str, fits: list[AbgFit], prov: Provenance) -> str:
    """FRED's ABg scatterer (Acoef, Bcoef, G; no incidence dependence): one scatterer per
    incidence, to be chosen by the incidence the design sees."""
    lines = _head(name, "FRED (ABg scatterer: Acoef, Bcoef, G; one per incidence)", prov)
    lines += ["#name\tincidence_deg\tAcoef\tBcoef\tG\tu(A)\tu(B)\tu(G)\tTIS"]
    lines += [f"{name}_{f.theta_i_deg:g}deg\t{_row(f)}" for f in fits]
    return "\n".join(lines) + "\n"


def tracepro_text(name: str, fits: list[AbgFit], prov: Provenance) -> str:
    """A TracePro surface property's BRDF ABg rows (Angle, A, B, g per incidence)."""
    lines = _head(name, "TracePro (surface property, BRDF ABg rows per incidence)", prov)
    lines += ["#Angle\tA\tB\tg\tu(A)\tu(B)\tu(g)\tTIS", *(_row(f) for f in fits)]
    return "\n".join(lines) + "\n"


def abg_json(name: str, run_id: str, fits: list[AbgFit], prov: Provenance) -> str:
    body = {"sample": name, "run": run_id, "model": "A / (B + |beta - beta0|^g)",
            "coverage_factor": 1, "parameters_log": ["ln A", "ln B", "g"],
            "provenance": prov.as_dict(), "classes": list(CLASSES),
            "fits": [asdict(f) for f in fits]}
    return json.dumps(body, indent=1, allow_nan=False) + "\n"


def write_abg_export(store: RunStore, path: str | Path | None = None, *,
                     phase: str = "acquire", max_extrapolated: float | None = None):  # type: ignore[no-untyped-def]
    """Fit the run's points of ``phase`` and write ``<phase>.abg.json`` (fits, covariance,
    residuals) with ``.opticstudio.txt``, ``.fred.txt`` and ``.tracepro.txt`` beside it and its
    ``.meta.json``; refused (nothing written) where a fit is or beyond ``max_extrapolated``."""
    from .exports import ALL_PHASES, _output, export_e2387, merged_points, write_with_metadata

    points = merged_points([store])[0][1] if phase == ALL_PHASES else store.points(phase)
    fits, prov = fit_run(points)
    check_extrapolated(prov, max_extrapolated, "abg")
    out, inside = _output(store, path, f"{phase}.abg.json", False)
    meta = store.metadata
    name = str(meta.get("sample", {}).get("id", "") or "sample")
    stem = out.name.removesuffix(".json").removesuffix(".abg")
    others = {
        out.with_name(f"{stem}.opticstudio.txt"):
            opticstudio_text(name, meta.get("wavelength_m"), fits, prov).encode("utf-8"),
        out.with_name(f"{stem}.fred.txt"): fred_text(name, fits, prov).encode("utf-8"),
        out.with_name(f"{stem}.tracepro.txt"): tracepro_text(name, fits, prov).encode("utf-8"),
    }
    return write_with_metadata(out, inside, abg_json(name, store.run_id, fits, prov)
                               .encode("utf-8"), "abg", prov, max_extrapolated,
                               {"run": store.run_id}, others,
                               e2387=export_e2387(store, points))
