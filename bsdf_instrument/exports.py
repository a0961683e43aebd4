"""Exports of a run's points: CSV (one row per point) and Zemax tabular BSDF (``.bsdf``).

Zemax/Radiant tabular BSDF (Zemax OpticStudio "BSDF data", Radiant
"BSDF Data Interchange"): ``ScatterRadial``/``ScatterAzimuth`` are measured
about the *specular* direction, rows = azimuth, columns = radial, one ``TIS`` + nAz × nRad block
per (SampleRotation, AngleOfIncidence). Our points are in the sample's normal frame, so each grid
node is mapped back to the normal frame and the BSDF there is interpolated from the measured
points of that incidence.

Convention (the ANSYS converter's, derived in docs/files.md): with the incidence azimuth rotated
to φ = 0, the specular direction is s = (−sin θi, 0, cos θi); azimuth 0 is t0 = (cos θi, 0,
sin θi) (from the specular direction towards the normal), azimuth 90° is t90 = s × t0 = +Y. A
node (radial r, azimuth a) is d = cos r·s + sin r·(cos a·t0 + sin a·t90). ``SampleRotation`` is
the incidence azimuth φi (deg) [the 90° offset to Zemax's "normal of the plane of incidence"
definition is unverified; irrelevant for a single rotation]. ``AngleOfIncidence`` is θi. Nodes
below the horizon (θs ≥ 90°) are 0.

Interpolation: linear in the projected disk (sin θs cos φ, sin θs sin φ) between measured
directions (Delaunay); outside their hull 0 (``fill="zero"``, the default) or the nearest
measured direction's value (``fill="nearest"``, only when asked), counted either way
(:mod:`bsdf_instrument.provenance`: console, comments, ``<file>.meta.json``).
For a Lambertian sample every measured value is ρ/π, so the map is exact. Otherwise
the error is the linear-interpolation error of the BSDF over one measured spacing, and
extrapolated nodes carry the difference between the nearest measured direction and the node.
TIS = ∫∫ BSDF cos θs sin θs dθs dφs over the normal-frame hemisphere (midpoint rule, 0.5° × 1°),
from the same interpolant.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import LinearNDInterpolator
from scipy.spatial import QhullError, cKDTree

from drivers.errors import ConfigurationError

from .e2387 import comment_lines, e2387_metadata, with_xml_comment, xml_comment
from .provenance import (
    EXTRAPOLATED,
    INTERPOLATED,
    MEASURED,
    MEASURED_TOL_DEG,
    Provenance,
    check_extrapolated,
    check_fill,
    combine,
    metadata_path,
    metadata_text,
)
from .store import PointRecord, RunStore, confined, write_run_file
from .uncertainty import KEYS

Arr = NDArray[np.float64]

#: ``theta_i_deg`` … ``phi_s_deg``: the commanded field angles exactly as the sequence file gives
#: them (``df.theta_s_deg == 15`` matches); ``beta_deg``: the stage angle as the stage reported
#: it (achieved); ``control_error_estimated_arcsec``: the control error acquire *estimated* for
#: the point (eq. 19's input), not a measurement; ``achieved_*_deg``: the angles a measurement at
#: the point shows were realised (closed-loop fine control's kept S3 measurement), empty where
#: nothing was measured there; ``u_<component>_sr-1``: each budget component's contribution
#: |c|·u(x) to ``bsdf_std_sr-1`` (the combined standard uncertainty, their root-sum-square),
#: ``angle_sensitivity_per_rad`` the angle term's |∂ln BSDF/∂θ| and ``angle_model`` how it was
#: found, ``U_bsdf_sr-1`` the expanded uncertainty k·u with ``coverage_factor`` k
#: (:mod:`bsdf_instrument.uncertainty`); empty for a point stored without its budget
BUDGET_CSV_COLUMNS = (*(f"u_{k}_sr-1" for k in KEYS), "angle_sensitivity_per_rad",
                      "angle_model", "coverage_factor", "U_bsdf_sr-1")
CSV_COLUMNS = ("phase", "field_index", "theta_i_deg", "phi_i_deg", "theta_s_deg", "phi_s_deg",
               "bsdf_sr-1", "bsdf_std_sr-1", "beta_deg", "s_scat_A", "s_scat_std_A", "s_src_A",
               "s_dark_A", "control_error_estimated_arcsec", "true_bsdf_sr-1", "time_s",
               *(f"joint_{k}_deg" for k in range(1, 7)),
               "achieved_theta_i_deg", "achieved_phi_i_deg", "achieved_theta_s_deg",
               "achieved_phi_s_deg", *BUDGET_CSV_COLUMNS)
SYMMETRIES = ("PlaneSymmetrical", "Asymmetrical")
_ARCSEC = math.pi / 180 / 3600


def _output(store: RunStore, path: str | Path | None, default: str, within_run: bool
            ) -> tuple[Path, bool]:
    """Where an export goes, and whether that is inside the run folder: the run's exports/ by
    default, confined (no link out of the run folder) then and when ``within_run``."""
    if path is None:
        out, inside = confined(store.run_dir, Path(store.exports_dir.name) / default), True
    elif within_run:
        out, inside = confined(store.run_dir, path), True
    else:
        out, inside = Path(path), False
    out.parent.mkdir(parents=True, exist_ok=True)
    return out, inside


def output_path(store: RunStore, path: str | Path | None, default: str) -> tuple[Path, bool]:
    """Where an export of ``store`` goes (``path``, else RUN_DIR/exports/``default``) and
    whether that is inside the run folder (for :func:`write_with_metadata`)."""
    return _output(store, path, default, False)


def _write(out: Path, inside: bool, data: bytes) -> None:
    """Write an export; inside the run folder never through a link (:func:`write_run_file`)."""
    if inside:
        write_run_file(out, data)
    else:
        out.write_bytes(data)


@dataclass(frozen=True)
class Written:
    """An export on disk: its file(s), where its numbers come from, and its metadata file."""

    path: Path
    provenance: Provenance
    metadata: Path
    others: tuple[Path, ...] = ()


def write_with_metadata(out: Path, inside: bool, data: bytes, fmt: str, prov: Provenance,
                        max_extrapolated: float | None, extra: dict[str, object] | None = None,
                        others: dict[Path, bytes] | None = None, *,
                        e2387: dict[str, object] | None = None) -> Written:
    """Write an export, the files that go with it (``others``) and ``<file>.meta.json``
    (format, :class:`Provenance`, threshold, ``extra``, the ASTM E2387 block ``e2387``:
    :func:`export_e2387`); the caller has already checked the threshold, so a refused export
    writes nothing."""
    if e2387 is not None:
        extra = {**(extra or {}), "e2387": e2387}
    meta = metadata_path(out)
    _write(out, inside, data)
    for path, body in (others or {}).items():
        _write(path, inside, body)
    _write(meta, inside, metadata_text(fmt, prov, max_extrapolated, extra).encode("utf-8"))
    return Written(out, prov, meta, tuple(others or {}))


# --- ASTM E2387 metadata ------------------------------------------------------------------
def export_e2387(store: RunStore, points: list[PointRecord]) -> dict[str, object]:
    """The E2387 block of an export of ``points`` of ``store``'s run
    (:func:`bsdf_instrument.e2387.e2387_metadata`, with the points' incidences)."""
    d = 180.0 / math.pi
    inc = sorted({(round(p.theta_i * d, 6), round(p.phi_i * d % 360.0, 6)) for p in points})
    return e2387_metadata(store.metadata, inc)


def lbnl_xml_metadata(store: RunStore, points: list[PointRecord], xml: bytes
                      ) -> tuple[bytes, dict[str, object]]:
    """The LBNL XML export's metadata block: (``xml`` with an XML comment after its
    declaration holding the E2387 items and the measured points with u(BSDF) and U, the
    E2387 block for ``write_with_metadata(..., e2387=...)``). For ``lbnl_xml.py`` to call."""
    block = export_e2387(store, points)
    return with_xml_comment(xml, xml_comment(block, points)), block


# --- CSV -------------------------------------------------------------------------------------
def _fmt(v: float | None, scale: float = 1.0) -> str:
    return "" if v is None or not math.isfinite(v) else repr(float(v) * scale)


def commanded_angles_deg(store: RunStore, points: list[PointRecord]
                         ) -> dict[tuple[str, int], tuple[float, ...]]:
    """(phase, field index) → [θi, φi, θs, φs] in degrees as the run's sequence gives them, for
    the ``points`` whose stored angles are that field's (within the store's field match); the
    others (no sequence recorded, a point of another field) are not in the map."""
    from bsdf_instrument.config.sequence import commanded_fields_deg
    from bsdf_instrument.store import FIELD_MATCH_RAD, SEQUENCE_CONTENT

    raw = store.meta_value(SEQUENCE_CONTENT)
    if raw is None:
        return {}
    try:
        by_label = commanded_fields_deg(json.loads(raw))
    except (ValueError, KeyError, TypeError, AttributeError):
        return {}
    out: dict[tuple[str, int], tuple[float, ...]] = {}
    for p in points:
        grid = by_label.get(p.phase)
        if grid is None or not 0 <= p.field_index < len(grid):
            continue
        deg = grid[p.field_index]
        stored = np.array([p.theta_i, p.phi_i, p.theta_s, p.phi_s])
        if np.all(np.abs(np.radians(deg) - stored) <= FIELD_MATCH_RAD):
            out[(p.phase, p.field_index)] = tuple(float(v) for v in deg)
    return out


def _csv_rows(store: RunStore, points: list[PointRecord], run: str | None = None
              ) -> list[list[object]]:
    d = 180.0 / math.pi
    commanded = commanded_angles_deg(store, points)
    rows: list[list[object]] = []
    for p in points:
        given = commanded.get((p.phase, p.field_index))
        angles = ([_fmt(v) for v in given] if given is not None else
                  [_fmt(a, d) for a in (p.theta_i, p.phi_i, p.theta_s, p.phi_s)])
        rows.append([*(() if run is None else (run,)), p.phase, p.field_index, *angles,
                     _fmt(p.bsdf), _fmt(p.bsdf_std), _fmt(p.beta, d), _fmt(p.s_scat),
                     _fmt(p.s_scat_std), _fmt(p.s_src), _fmt(p.s_dark),
                     _fmt(p.orientation_error, 1 / _ARCSEC), _fmt(p.true_bsdf), _fmt(p.time),
                     *(_fmt(q, d) for q in (p.joints or (None,) * 6)),
                     *(_fmt(a, d) for a in (p.achieved or (None,) * 4)),
                     *_budget_cells(p)])
    return rows


def _budget_cells(p: PointRecord) -> list[object]:
    """The :data:`BUDGET_CSV_COLUMNS` of a point (empty without a stored budget)."""
    b = p.budget
    if b is None:
        return [""] * len(BUDGET_CSV_COLUMNS)
    by = {c.key: c for c in b.components}
    angle = by.get("angle")
    sens = (angle.sensitivity / abs(b.bsdf) if angle is not None and b.bsdf else None)
    return [*(_fmt(by[k].contribution) if k in by else "" for k in KEYS), _fmt(sens),
            b.angle_model, _fmt(b.k), _fmt(b.expanded)]


def export_csv(store: RunStore, path: str | Path | None = None, *, phase: str | None = "acquire",
               within_run: bool = False) -> Path:
    """One row per point, angles in degrees (see :data:`CSV_COLUMNS`). Returns the path.

    ``path`` None → ``<run>/exports/points.csv``; ``within_run=True`` → ``path`` is relative to
    the run folder and may not leave it; otherwise any path the caller gives. ``phase``
    :data:`ALL_PHASES` → every acquire phase of the run (:func:`merged_points`).
    """
    return write_csv(store, path, phase=phase, within_run=within_run).path


def csv_provenance(n_rows: int) -> Provenance:
    """A CSV holds the measured points only: every row measured, nothing filled, no TIS."""
    return Provenance("none", (n_rows, 0, 0), None, 0.0, "rows")


def write_csv(store: RunStore, path: str | Path | None = None, *, phase: str | None = "acquire",
              within_run: bool = False) -> Written:
    """:func:`export_csv` with its metadata file and provenance (every row measured)."""
    out, inside = _output(store, path, "points.csv" if phase is None else f"{phase}.csv",
                          within_run)
    points = (merged_points([store])[0][1] if phase == ALL_PHASES else store.points(phase))
    f = io.StringIO(newline="")
    w = csv.writer(f)
    w.writerow(CSV_COLUMNS)
    w.writerows(_csv_rows(store, points))
    return write_with_metadata(out, inside, f.getvalue().encode("utf-8"), "csv",
                               csv_provenance(len(points)), None, {"run": store.run_id},
                               e2387=export_e2387(store, points))


# --- merging acquire phases and runs ---------------------------------------------------
#: ``--phase all``: every acquire phase of the run(s), merged
ALL_PHASES = "all"
#: a merge of several runs: a leading column naming each row's run (its run id)
MERGED_CSV_COLUMNS = ("run", *CSV_COLUMNS)


def acquire_phases(store: RunStore) -> list[str]:
    """The acquire phases that stored points (``acquire``, ``acquire-2``, ...), in run order."""
    seen = dict.fromkeys(p.phase for p in store.points(None))
    return [k for k in seen if k == "acquire" or k.startswith("acquire-")]


def _identity(store: RunStore) -> tuple[str, str]:
    """(sample id, bench config hash) a merge must share."""
    sample = store.metadata.get("sample") or {}
    return str(sample.get("id", "")), str(store.recorded_hashes()[0] or "")


def check_mergeable(stores: list[RunStore]) -> None:
    """Refuse to merge runs of different samples or benches (ConfigurationError naming both):
    their points are not one sample's BSDF on one calibrated bench."""
    first = stores[0]
    sample0, bench0 = _identity(first)
    for other in stores[1:]:
        sample, bench = _identity(other)
        if sample != sample0:
            raise ConfigurationError(
                f"cannot merge runs of different samples: {first.run_dir} measured "
                f"{sample0!r}, {other.run_dir} {sample!r}", file=str(other.run_dir),
                field="RUN_DIR", value=sample, hint="export each sample's runs separately")
        if bench != bench0:
            raise ConfigurationError(
                f"cannot merge runs of different benches: {first.run_dir} ran on bench config "
                f"{bench0[:12]}…, {other.run_dir} on {bench[:12]}…", file=str(other.run_dir),
                field="RUN_DIR", value=bench[:12],
                hint="merge only runs made with the same bench file (same config hash)")


def merged_points(stores: list[RunStore]) -> list[tuple[RunStore, list[PointRecord]]]:
    """Per run (after :func:`check_mergeable`), the points of all its acquire phases in phase
    then field order. Duplicated fields (the same angles in two phases or runs) are all kept:
    each is a measurement, told apart by its phase (and run) column; the Zemax export averages
    the values at one direction (:class:`HemisphereInterpolant`)."""
    check_mergeable(stores)
    out = []
    for store in stores:
        points = [p for phase in acquire_phases(store) for p in store.points(phase)]
        out.append((store, points))
    return out


def export_merged_csv(stores: list[RunStore], path: str | Path) -> Path:
    """Every acquire point of several runs of one sample on one bench in one CSV, with the
    leading ``run`` column (:data:`MERGED_CSV_COLUMNS`); duplicated fields kept, one row each."""
    return write_merged_csv(stores, path).path


def write_merged_csv(stores: list[RunStore], path: str | Path) -> Written:
    """:func:`export_merged_csv` with its metadata file and provenance."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    f = io.StringIO(newline="")
    w = csv.writer(f)
    w.writerow(MERGED_CSV_COLUMNS)
    n = 0
    everything: list[PointRecord] = []
    for store, points in merged_points(stores):
        w.writerows(_csv_rows(store, points, run=store.run_id))
        n += len(points)
        everything += points
    return write_with_metadata(out, False, f.getvalue().encode("utf-8"), "csv",
                               csv_provenance(n), None, {"runs": [s.run_id for s in stores]},
                               e2387=export_e2387(stores[0], everything))


def export_merged_zemax(stores: list[RunStore], path: str | Path, **options: object) -> Path:
    """The acquire points of several runs (or of one run's phases) as one Zemax ``.bsdf``;
    points at the same direction are averaged by the interpolant."""
    return write_merged_zemax(stores, path, **options).path


def write_merged_zemax(stores: list[RunStore], path: str | Path, *,
                       max_extrapolated: float | None = None, **options: object) -> Written:
    """:func:`export_merged_zemax` with its metadata file; refused (nothing written) beyond
    ``max_extrapolated``."""
    merged = merged_points(stores)
    points = [p for _, pts in merged for p in pts]
    table = zemax_table(points, **options)  # type: ignore[arg-type]
    assert table.provenance is not None
    check_extrapolated(table.provenance, max_extrapolated, "zemax")
    runs = ", ".join(s.run_id for s, _ in merged)
    sample = stores[0].metadata.get("sample", {}).get("id", "")
    block = export_e2387(stores[0], points)
    extra = (f"runs {runs} (acquire phases merged); sample {sample}", *comment_lines(block))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    text = zemax_text(ZemaxBsdf(**{**table.__dict__, "comments": extra + table.comments}))
    return write_with_metadata(out, False, text.encode("utf-8"), "zemax", table.provenance,
                               max_extrapolated, {"runs": [s.run_id for s in stores]},
                               e2387=block)


# --- frames --------------------------------------------------------------------------------
def normal_to_specular(theta_i: ArrayLike, theta_s: ArrayLike, phi_rel: ArrayLike
                       ) -> tuple[Arr, Arr]:
    """Normal-frame scatter direction (θs, φs − φi) → (radial, azimuth) about specular, rad.

    Azimuth in [0, 2π)."""
    ti, ts, ph = (np.asarray(x, float) for x in (theta_i, theta_s, phi_rel))
    d = np.stack(np.broadcast_arrays(np.sin(ts) * np.cos(ph), np.sin(ts) * np.sin(ph),
                                     np.cos(ts)), axis=-1)
    s = np.stack(np.broadcast_arrays(-np.sin(ti), 0.0 * ti, np.cos(ti)), axis=-1)
    t0 = np.stack(np.broadcast_arrays(np.cos(ti), 0.0 * ti, np.sin(ti)), axis=-1)
    radial = np.arctan2(np.linalg.norm(np.cross(d, s), axis=-1), np.sum(d * s, axis=-1))
    az = np.arctan2(d[..., 1], np.sum(d * t0, axis=-1)) % (2 * np.pi)
    return radial, az


def specular_to_normal(theta_i: ArrayLike, radial: ArrayLike, azimuth: ArrayLike
                       ) -> tuple[Arr, Arr]:
    """(radial, azimuth) about specular → normal-frame (θs, φs − φi), rad; θs may exceed π/2
    (below the horizon)."""
    ti, r, a = (np.asarray(x, float) for x in (theta_i, radial, azimuth))
    st, ct = np.sin(ti), np.cos(ti)
    x = np.cos(r) * (-st) + np.sin(r) * np.cos(a) * ct
    y = np.sin(r) * np.sin(a)
    z = np.cos(r) * ct + np.sin(r) * np.cos(a) * st
    return np.arctan2(np.hypot(x, y), z), np.arctan2(y, x)


class HemisphereInterpolant:
    """BSDF over normal-frame directions of one incidence, from scattered measured points.

    Linear in the projected disk inside the measured hull, nearest direction outside.
    ``fold=True`` mirrors φ → −φ (plane-symmetric data).
    """

    def __init__(self, theta_s: ArrayLike, phi_rel: ArrayLike, values: ArrayLike,
                 fold: bool = False):
        self.fold = fold
        u = self._unit(np.asarray(theta_s, float), np.asarray(phi_rel, float))
        v = np.asarray(values, float)
        key = np.round(u, 9)
        uniq, inverse = np.unique(key, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        sums = np.zeros(len(uniq))
        np.add.at(sums, inverse, v)
        self.values = sums / np.bincount(inverse)
        self.u = uniq
        self.tree = cKDTree(self.u)
        self.linear: LinearNDInterpolator | None = None
        xy = self.u[:, :2]
        if len(xy) >= 3 and np.linalg.matrix_rank(xy - xy.mean(axis=0), tol=1e-9) == 2:
            try:
                self.linear = LinearNDInterpolator(xy, self.values)
            except QhullError:
                self.linear = None

    def _unit(self, theta: Arr, phi: Arr) -> Arr:
        u = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)],
                     axis=-1)
        if self.fold:
            u[..., 1] = np.abs(u[..., 1])
        return u

    def __call__(self, theta_s: ArrayLike, phi_rel: ArrayLike, fill: str = "nearest"
                 ) -> tuple[Arr, NDArray[np.bool_]]:
        """(values, extrapolated mask) at the given normal-frame directions; outside the
        measured hull the value is the nearest measured direction's (``fill="nearest"``) or 0
        (``fill="zero"``)."""
        u = self._unit(np.asarray(theta_s, float), np.asarray(phi_rel, float))
        shape = u.shape[:-1]
        flat = u.reshape(-1, 3)
        out = np.full(len(flat), np.nan)
        if self.linear is not None:
            out = np.asarray(self.linear(flat[:, :2]), float).ravel()
        miss = ~np.isfinite(out)
        if np.any(miss):
            if fill == "zero":
                out[miss] = 0.0
            else:
                _, idx = self.tree.query(flat[miss])
                out[miss] = self.values[idx]
        return out.reshape(shape), miss.reshape(shape)

    def classify(self, theta_s: ArrayLike, phi_rel: ArrayLike,
                 extrapolated: NDArray[np.bool_] | None = None) -> NDArray[np.int8]:
        """:data:`~bsdf_instrument.provenance.MEASURED` / ``INTERPOLATED`` / ``EXTRAPOLATED``
        per direction (see :mod:`bsdf_instrument.provenance`). ``extrapolated``: the mask a
        call of this interpolant at the same directions returned (else it is evaluated here
        again)."""
        u = self._unit(np.asarray(theta_s, float), np.asarray(phi_rel, float))
        shape = u.shape[:-1]
        flat = u.reshape(-1, 3)
        extra = self(theta_s, phi_rel)[1] if extrapolated is None else extrapolated
        dist, _ = self.tree.query(flat)
        tol = 2 * math.sin(math.radians(MEASURED_TOL_DEG) / 2)  # chord of the angle
        code = np.where(extra.ravel(), EXTRAPOLATED, INTERPOLATED).astype(np.int8)
        code[dist <= tol] = MEASURED
        return code.reshape(shape)


def _hemisphere_cells(n_theta: int, n_phi: int) -> tuple[Arr, Arr, Arr]:
    """Midpoint cells of the hemisphere (θ, φ, cos θ dΩ)."""
    dt, dp = (math.pi / 2) / n_theta, 2 * math.pi / n_phi
    th = (np.arange(n_theta) + 0.5) * dt
    ph = (np.arange(n_phi) + 0.5) * dp - math.pi
    T, P = np.meshgrid(th, ph, indexing="ij")
    return T, P, np.cos(T) * np.sin(T) * dt * dp


def hemisphere_tis(interp: HemisphereInterpolant, n_theta: int = 180, n_phi: int = 360,
                   fill: str = "nearest") -> tuple[float, float]:
    """(TIS, share of TIS from extrapolated directions): ∫∫ f cos θ sin θ dθ dφ, midpoint rule,
    with ``fill`` outside the measured hull (the share always from the nearest fill)."""
    tis, shares = tis_shares(interp, n_theta, n_phi, fill)
    return tis, shares[EXTRAPOLATED]


def tis_shares(interp: HemisphereInterpolant, n_theta: int = 180, n_phi: int = 360,
               fill: str = "nearest") -> tuple[float, tuple[float, float, float]]:
    """(TIS with ``fill``, shares of the nearest-filled TIS from measured, interpolated and
    extrapolated directions)."""
    T, P, w = _hemisphere_cells(n_theta, n_phi)
    f, extra = interp(T, P, "nearest")
    code = interp.classify(T, P, extra)
    power = f * w
    total = float(np.sum(power))
    shares = tuple(float(np.sum(power[code == k]) / total) if total else 0.0
                   for k in range(3))
    written = float(np.sum(np.where(extra, 0.0, power))) if fill == "zero" else total
    return written, shares  # type: ignore[return-value]


# --- Zemax tabular BSDF ----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ZemaxBsdf:
    """A Zemax tabular BSDF: angles in degrees, ``data[rot, aoi, az, rad]`` in sr⁻¹."""

    symmetry: str
    sample_rotation: Arr
    angle_of_incidence: Arr
    azimuth: Arr
    radial: Arr
    tis: Arr  # (nRot, nAoI)
    data: Arr  # (nRot, nAoI, nAz, nRad)
    spectral_content: str = "Monochrome"
    scatter_type: str = "BRDF"
    comments: tuple[str, ...] = ()
    provenance: Provenance | None = None


def _grid_line(values: Arr) -> str:
    return "\t".join(f"{v:g}" for v in values)


def zemax_text(table: ZemaxBsdf) -> str:
    """``table`` in the Zemax tabular format (Source Measured, Monochrome)."""
    lines = [f"# {c}" for c in table.comments]
    lines += ["Source\tMeasured", f"Symmetry\t{table.symmetry}",
              f"SpectralContent\t{table.spectral_content}", f"ScatterType\t{table.scatter_type}"]
    for name, values in (("SampleRotation", table.sample_rotation),
                         ("AngleOfIncidence", table.angle_of_incidence),
                         ("ScatterAzimuth", table.azimuth), ("ScatterRadial", table.radial)):
        lines += [f"{name}\t{len(values)}", _grid_line(values)]
    lines += ["", table.spectral_content, "DataBegin"]
    for r in range(len(table.sample_rotation)):
        for a in range(len(table.angle_of_incidence)):
            lines.append(f"TIS\t{table.tis[r, a]:.6g}")
            lines += ["\t".join(f"{v:.6e}" for v in row) for row in table.data[r, a]]
    lines.append("DataEnd")
    return "\n".join(lines) + "\n"


def write_zemax(table: ZemaxBsdf, path: str | Path) -> Path:
    """Write ``table`` in the Zemax tabular format (Source Measured, Monochrome)."""
    p = Path(path)
    p.write_text(zemax_text(table), encoding="utf-8")
    return p


def read_zemax(path: str | Path) -> ZemaxBsdf:
    """Parse a Zemax tabular BSDF (Monochrome); errors are ConfigurationErrors with the line."""
    p = Path(path)
    try:
        raw = p.read_text(encoding="utf-8", errors="strict").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigurationError(f"cannot read the BSDF file: {exc}", file=str(p)) from None
    comments = tuple(ln.lstrip("#").strip() for ln in raw if ln.lstrip().startswith("#"))
    tokens = [(i + 1, ln.split()) for i, ln in enumerate(raw)
              if ln.strip() and not ln.lstrip().startswith("#")]
    pos = 0

    def err(msg: str) -> ConfigurationError:
        line = tokens[pos][0] if pos < len(tokens) else len(raw)
        return ConfigurationError(msg, file=str(p), line=line)

    def take(keyword: str) -> list[str]:
        nonlocal pos
        if pos >= len(tokens) or tokens[pos][1][0] != keyword:
            got = tokens[pos][1][0] if pos < len(tokens) else "end of file"
            raise err(f"expected {keyword!r}, found {got!r}")
        out = tokens[pos][1][1:]
        pos += 1
        return out

    def numbers(n: int) -> Arr:
        nonlocal pos
        vals: list[float] = []
        while len(vals) < n:
            if pos >= len(tokens):
                raise err(f"expected {n} numbers, found {len(vals)}")
            try:
                vals += [float(t) for t in tokens[pos][1]]
            except ValueError:
                raise err(f"expected numbers, found {' '.join(tokens[pos][1])!r}") from None
            pos += 1
        if len(vals) != n:
            raise err(f"expected {n} numbers, found {len(vals)}")
        return np.asarray(vals)

    def count(keyword: str) -> Arr:
        arg = take(keyword)
        try:
            n = int(arg[0])
        except (IndexError, ValueError):
            raise err(f"{keyword} needs a count") from None
        return numbers(n)

    head = {k: take(k) for k in ("Source", "Symmetry", "SpectralContent", "ScatterType")}
    rot, aoi = count("SampleRotation"), count("AngleOfIncidence")
    az, rad = count("ScatterAzimuth"), count("ScatterRadial")
    spectral = head["SpectralContent"][0] if head["SpectralContent"] else ""
    if spectral != "Monochrome":
        raise err(f"only Monochrome is supported, got {spectral!r}")
    take("Monochrome")
    take("DataBegin")
    tis = np.zeros((rot.size, aoi.size))
    data = np.zeros((rot.size, aoi.size, az.size, rad.size))
    for r in range(rot.size):
        for a in range(aoi.size):
            t = take("TIS")
            try:
                tis[r, a] = float(t[0])
            except (IndexError, ValueError):
                raise err("TIS needs a value") from None
            data[r, a] = numbers(az.size * rad.size).reshape(az.size, rad.size)
    take("DataEnd")
    return ZemaxBsdf(symmetry=head["Symmetry"][0], sample_rotation=rot, angle_of_incidence=aoi,
                     azimuth=az, radial=rad, tis=tis, data=data, spectral_content=spectral,
                     scatter_type=head["ScatterType"][0], comments=comments)


def zemax_table(points: list[PointRecord], *, symmetry: str = "auto",
                radial_deg: ArrayLike | None = None, azimuth_deg: ArrayLike | None = None,
                value: str = "bsdf", fill: str = "zero") -> ZemaxBsdf:
    """Map measured points onto a Zemax grid (see the module docstring for the convention).

    ``symmetry="auto"``: PlaneSymmetrical when every point lies on one side of (or in) the plane
    of incidence, else Asymmetrical. Defaults: radial 0..90° by 2°, azimuth 0..180° (or 0..360°)
    by 5°. ``value`` is "bsdf" (measured) or "true_bsdf" (twin truth). ``fill``: what nodes
    outside the measured hull get, ``zero`` or ``nearest`` (:data:`~.provenance.FILLS`); the
    table's :class:`~.provenance.Provenance` counts them either way.
    """
    check_fill(fill)
    if not points:
        raise ConfigurationError("no points to export", field="points",
                                 hint="run an acquire phase first")
    arr = np.array([[p.theta_i, p.phi_i, p.theta_s, p.phi_s] for p in points], float)
    vals = np.array([getattr(p, value) for p in points], dtype=float)
    if not np.all(np.isfinite(vals)):
        raise ConfigurationError(f"some points have no {value}", field=value)
    phi_rel = arr[:, 3] - arr[:, 1]
    side = np.sin(phi_rel)
    if symmetry == "auto":
        one_side = np.all(side >= -1e-9) or np.all(side <= 1e-9)
        symmetry = "PlaneSymmetrical" if one_side else "Asymmetrical"
    if symmetry not in SYMMETRIES:
        raise ConfigurationError(f"unknown symmetry {symmetry!r}", field="symmetry",
                                 value=symmetry, hint="PlaneSymmetrical or Asymmetrical")
    fold = symmetry == "PlaneSymmetrical"
    rad = np.arange(0.0, 90.0 + 1e-9, 2.0) if radial_deg is None else np.asarray(radial_deg, float)
    if azimuth_deg is None:
        az = np.arange(0.0, (180.0 if fold else 360.0) + 1e-9, 5.0)
    else:
        az = np.asarray(azimuth_deg, float)
    ti_deg = np.round(np.degrees(arr[:, 0]), 6)
    pi_deg = np.round(np.degrees(arr[:, 1]) % 360.0, 6)
    aois, rots = np.unique(ti_deg), np.unique(pi_deg)
    data = np.zeros((rots.size, aois.size, az.size, rad.size))
    tis = np.zeros((rots.size, aois.size))
    blocks: list[tuple[Provenance, float]] = []
    A, R = np.meshgrid(np.radians(az), np.radians(rad), indexing="ij")
    for r_i, rot in enumerate(rots):
        for a_i, aoi in enumerate(aois):
            sel = (ti_deg == aoi) & (pi_deg == rot)
            if not np.any(sel):
                raise ConfigurationError(
                    f"no points at incidence θi={aoi:g}°, φi={rot:g}°: a Zemax file needs every "
                    "(SampleRotation, AngleOfIncidence) pair", field="points",
                    hint="export the CSV instead, or measure the full incidence grid")
            interp = HemisphereInterpolant(arr[sel, 2], phi_rel[sel], vals[sel], fold=fold)
            ts, pr = specular_to_normal(math.radians(aoi), R, A)
            f, outside = interp(ts, pr, fill)
            above = ts < math.pi / 2 - 1e-12
            data[r_i, a_i] = np.where(above, f, 0.0)
            code = interp.classify(ts, pr, outside)[above]
            tis[r_i, a_i], shares = tis_shares(interp, fill=fill)
            counts = tuple(int(np.sum(code == k)) for k in (MEASURED, INTERPOLATED,
                                                            EXTRAPOLATED))
            blocks.append((Provenance(fill, counts, shares, shares[EXTRAPOLATED]),  # type: ignore[arg-type]
                           tis[r_i, a_i]))
    prov = combine(blocks, fill)
    comments = (
        "bsdf-instrument export: specular-frame grid interpolated from normal-frame points",
        "convention: azimuth 0 = from specular towards the normal, 90 = sample +Y side; "
        "SampleRotation = incidence azimuth phi_i",
        "nodes below the horizon are 0 and not counted; inside the measured hull: linear in "
        "the projected disc; outside it: " + ("the nearest measured direction's value"
                                             if fill == "nearest" else "0 (fill zero)"),
        *prov.lines(),
    )
    return ZemaxBsdf(symmetry=symmetry, sample_rotation=rots, angle_of_incidence=aois,
                     azimuth=az, radial=rad, tis=tis, data=data, comments=comments,
                     provenance=prov)


def export_zemax(store: RunStore, path: str | Path | None = None, *, phase: str = "acquire",
                 within_run: bool = False, symmetry: str = "auto",
                 radial_deg: ArrayLike | None = None, azimuth_deg: ArrayLike | None = None,
                 value: str = "bsdf", fill: str = "zero",
                 max_extrapolated: float | None = None) -> Path:
    """Write the run's points of ``phase`` as a Zemax ``.bsdf`` (path rules as export_csv)."""
    return write_zemax_export(store, path, phase=phase, within_run=within_run,
                              symmetry=symmetry, radial_deg=radial_deg, azimuth_deg=azimuth_deg,
                              value=value, fill=fill, max_extrapolated=max_extrapolated).path


def write_zemax_export(store: RunStore, path: str | Path | None = None, *,
                       phase: str = "acquire", within_run: bool = False, symmetry: str = "auto",
                       radial_deg: ArrayLike | None = None,
                       azimuth_deg: ArrayLike | None = None, value: str = "bsdf",
                       fill: str = "zero", max_extrapolated: float | None = None) -> Written:
    """:func:`export_zemax` with its metadata file; refused (ConfigurationError, nothing
    written) when the extrapolated share exceeds ``max_extrapolated``."""
    points = merged_points([store])[0][1] if phase == ALL_PHASES else store.points(phase)
    table = zemax_table(points, symmetry=symmetry, radial_deg=radial_deg,
                        azimuth_deg=azimuth_deg, value=value, fill=fill)
    assert table.provenance is not None
    check_extrapolated(table.provenance, max_extrapolated, "zemax")
    out, inside = _output(store, path, f"{phase}.bsdf", within_run)
    meta = store.metadata
    block = export_e2387(store, points)
    extra = (f"run {store.run_id}; sample {meta.get('sample', {}).get('id', '')}; "
             f"wavelength_m {meta.get('wavelength_m')}", *comment_lines(block))
    text = zemax_text(ZemaxBsdf(**{**table.__dict__, "comments": extra + table.comments}))
    return write_with_metadata(out, inside, text.encode("utf-8"), "zemax", table.provenance,
                               max_extrapolated, {"run": store.run_id}, e2387=block)
