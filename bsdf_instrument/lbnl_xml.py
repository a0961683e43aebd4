"""LBNL BSDF XML (WINDOW, Radiance, EnergyPlus): an isotropic tensor tree written from our own
interpolant, wrapped by Radiance's ``rttree_reduce`` and ``wrapBSDF`` (from ``pyradiance``).

Why not ``pabopto2bsdf`` → ``bsdf2ttree``: pabopto2bsdf fits Gaussian lobes to the data and
never returns less than the 1st percentile of a log histogram of the values (``bsdf_min``, bins
≈7 % wide); a Lambertian ρ = 0.8 came back at 0.79–1.16 × ρ cell by cell (hemispherical 0.835,
reciprocity error 9 % on average), denser input only narrowed it (docs/exports.md).

Here every cell of the tree is our value at the cell's centre direction (bsdf2ttree's layout,
``eval_isotropic``: 2^order/2 incidences at sin θi = 1 − 2(ix+½)/2^order, φ = 180°, times
2^order × 2^order outgoing cells of the Shirley–Chiu square, each π/4^order of projected solid
angle). The value at an incidence θi between two measured ones is linear in θi between their
:class:`~bsdf_instrument.exports.HemisphereInterpolant` s, each evaluated at the outgoing
direction shifted by the move of the specular direction in the projected disc (Harvey's shift
invariance: a lobe follows its specular direction instead of splitting in two); beyond the
measured θi the nearest measured incidence, shifted the same way. ``rttree_reduce -t 0`` only
merges cells of equal values (lossless); its text keeps 7 decimals (4 significant digits below
0.001 sr⁻¹ and from 10 sr⁻¹).

Conventions (Radiance ``bsdf.h``): vectors point away from the surface, +Z is the side the
normal points to, "front" in the library. The sample front faces the beam, so these are
Radiance front reflection = checkBSDF's "Interior Refl" = WINDOW/XML ``Reflection Back``
(wrapBSDF ``-rb``, as bsdf2ttree labels +Z reflection). Directions are those of eq. 11 in S3
(:func:`bsdf_instrument.alignment.field_vectors`), x, y, z taken as Radiance's X, Y, Z: the
project's φ (from +Y towards −X) is Radiance's φ − 90°.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from drivers.errors import ConfigurationError

from .provenance import EXTRAPOLATED, INTERPOLATED, Provenance, check_extrapolated, combine
from .store import PointRecord, RunStore

Arr = NDArray[np.float64]
FILL = ("nearest measured direction; between incidences linear in θi with the specular shift, "
        "beyond them the nearest incidence shifted")
#: log2 of the tensor tree's grid per axis (bsdf2ttree's default -g 6: 64 × 64 outgoing cells,
#: 32 incidences, cells of 1.8° at the normal)
ORDER = 6
#: rttree_reduce's culling percentile: 0 merges only cells of equal value (lossless)
CULL_PCT = 0.0
#: SDsampR | SDsampSp | SDsampDf of Radiance's bsdf.h: all of the reflection, diffuse and not
REFLECTION = 0x1 | 0x4 | 0x8


def _pyradiance() -> Any:
    try:
        import pyradiance
    except ImportError:
        raise ConfigurationError("the lbnl-xml export needs pyradiance (the Radiance tools)",
                                 field="--format", value="lbnl-xml",
                                 hint="pip install 'bsdf-instrument[optics]'") from None
    return pyradiance


def square_to_disk(sx: ArrayLike, sy: ArrayLike) -> tuple[Arr, Arr]:
    """Radiance's ``square2disk`` (Shirley–Chiu, common/disk2square.c): [0,1]² → unit disc,
    area preserving, so a square cell is π/N² of projected solid angle."""
    a, b = 2.0 * np.asarray(sx, float) - 1.0, 2.0 * np.asarray(sy, float) - 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(a > -b, np.where(a > b, a, b), np.where(a < b, -a, -b))
        phi = np.where(a > -b, np.where(a > b, b / a, 2.0 - a / b),
                       np.where(a < b, 4.0 + b / a, np.where(b != 0, 6.0 - a / b, 0.0)))
    phi = (math.pi / 4) * phi
    r = r * 0.9999999999999
    return r * np.cos(phi), r * np.sin(phi)


@dataclass(frozen=True)
class TreeGrid:
    """Cell centres of an isotropic (rank 3) tensor tree of ``order``: the incidences' θi
    (rad, at φ = 180° in Radiance's frame) and the outgoing disc coordinates (x, y), each
    ``(2^order, 2^order)`` indexed [ox, oy]."""

    order: int
    theta_i: Arr
    out_x: Arr
    out_y: Arr

    @classmethod
    def of(cls, order: int = ORDER) -> TreeGrid:
        n = 1 << order
        sin_i = 1.0 - 2.0 * (np.arange(n // 2) + 0.5) / n
        c = (np.arange(n) + 0.5) / n
        x, y = square_to_disk(*np.meshgrid(c, c, indexing="ij"))
        return cls(order, np.arcsin(sin_i), x, y)


class IncidenceInterpolant:
    """The BSDF (sr⁻¹) of an isotropic run at any (θi, θs, φs − φi): per measured incidence a
    :class:`~bsdf_instrument.exports.HemisphereInterpolant`, between incidences linear in θi
    after shifting each by the move of the specular direction (module docstring)."""

    def __init__(self, points: list[PointRecord]):
        from .exports import HemisphereInterpolant

        phis = sorted({round(math.degrees(p.phi_i) % 360.0, 6) for p in points})
        if len(phis) != 1:
            raise ConfigurationError(
                f"the lbnl-xml export writes an isotropic tensor tree, the run has incidences "
                f"at {len(phis)} azimuths φi = {', '.join(f'{v:g}' for v in phis)}°",
                field="--format", value="lbnl-xml", hint="export one incidence azimuth")
        by: dict[float, list[PointRecord]] = {}
        for p in points:
            by.setdefault(round(p.theta_i, 9), []).append(p)
        if len(by) < 2:
            raise ConfigurationError(f"the lbnl-xml export needs two or more incidence angles, "
                                     f"the run has {len(by)}", field="--format",
                                     value="lbnl-xml", hint="measure at least two θi")
        self.theta_i = np.array(sorted(by))
        self.parts = [HemisphereInterpolant([p.theta_s for p in by[t]],
                                            [p.phi_s - p.phi_i for p in by[t]],
                                            [p.bsdf for p in by[t]]) for t in sorted(by)]

    def _one(self, k: int, theta_i: float, theta_s: Arr, phi_rel: Arr) -> Arr:
        """Incidence k's interpolant at the directions shifted by sin θi − sin θk along the
        incidence plane (the specular direction at −sin θ), clipped to the horizon."""
        bx = np.sin(theta_s) * np.cos(phi_rel) + (math.sin(theta_i)
                                                  - math.sin(self.theta_i[k]))
        by = np.sin(theta_s) * np.sin(phi_rel)
        r = np.hypot(bx, by)
        scale = np.where(r > 1.0 - 1e-12, (1.0 - 1e-12) / np.maximum(r, 1e-300), 1.0)
        return self.parts[k](np.arcsin(r * scale), np.arctan2(by, bx), "nearest")[0]

    def __call__(self, theta_i: float, theta_s: ArrayLike, phi_rel: ArrayLike) -> Arr:
        """BSDF at one incidence θi (rad) and the scattered directions (θs, φs − φi) (rad)."""
        ts, pr = np.broadcast_arrays(np.asarray(theta_s, float), np.asarray(phi_rel, float))
        k = int(np.searchsorted(self.theta_i, theta_i))
        if k == 0 or k == len(self.theta_i):
            return self._one(min(k, len(self.theta_i) - 1), theta_i, ts, pr)
        t0, t1 = self.theta_i[k - 1], self.theta_i[k]
        w = (theta_i - t0) / (t1 - t0)
        return (1 - w) * self._one(k - 1, theta_i, ts, pr) + w * self._one(k, theta_i, ts, pr)

    def extrapolated_incidences(self, grid: TreeGrid) -> int:
        """How many of the tree's incidences lie outside the measured θi range."""
        lo, hi = self.theta_i[0], self.theta_i[-1]
        return int(np.sum((grid.theta_i < lo - 1e-9) | (grid.theta_i > hi + 1e-9)))


def tree_values(interp: IncidenceInterpolant, grid: TreeGrid) -> NDArray[np.float32]:
    """The rank-3 tree's cells ``(2^order/2, 2^order, 2^order)`` [ix, ox, oy]: the value at
    each cell centre. Radiance's frame puts the incidence at φ = 180°, so φs − φi =
    atan2(y, x) − 180° (the project's and Radiance's φ differ by a constant)."""
    theta_s = np.arcsin(np.minimum(np.hypot(grid.out_x, grid.out_y), 1.0))
    phi_rel = np.arctan2(grid.out_y, grid.out_x) - math.pi
    return np.stack([interp(float(t), theta_s, phi_rel) for t in grid.theta_i]
                    ).astype(np.float32)


def _tool(pr: Any, name: str) -> str:
    return str(Path(pr.anci.BINPATH) / name)


def _run(cmd: list[str], data: bytes | None = None) -> bytes:
    run = subprocess.run(cmd, input=data, capture_output=True, check=False)
    if run.returncode != 0 or not run.stdout:
        msg = run.stderr.decode("utf-8", "replace").strip().splitlines()
        raise ConfigurationError(f"{Path(cmd[0]).name} failed: "
                                 f"{msg[-1] if msg else run.returncode}",
                                 field="--format", value="lbnl-xml")
    return run.stdout


def xml_bytes(points: list[PointRecord], name: str, order: int = ORDER,
              cull_pct: float = CULL_PCT) -> bytes:
    """The isotropic tensor-tree XML of ``points`` (one incidence azimuth, reflection)."""
    pr = _pyradiance()
    cells = tree_values(IncidenceInterpolant(points), TreeGrid.of(order))
    tree = _run([_tool(pr, "rttree_reduce"), "-h", "-ff", "-r", "3", "-t", f"{cull_pct:g}",
                 "-g", str(order)], cells.astype("<f4").tobytes())
    safe = re.sub(r"[^A-Za-z0-9 ._-]", "_", name)
    with tempfile.TemporaryDirectory(prefix="bsdf-xml-") as tmp:
        f = Path(tmp) / "y.dat"
        f.write_bytes(tree)
        return _run([_tool(pr, "wrapBSDF"), "-a", "t3", "-s", "CIE-Y", "-rb", str(f),
                     "-f", f"n={safe}", "-C",
                     f"bsdf-instrument: tensor tree of order {order} from the measured "
                     f"interpolant at cell centres; {FILL}"])


def check_bsdf(path: str | Path) -> dict[str, float]:
    """checkBSDF's figures per component, as fractions: "Interior Refl" is its "Lambertian"
    column (π × the tree's smallest value, which the loader moves into a diffuse component),
    "Interior Refl max" its "Max. Tot. Dir" (the largest directional-hemispherical value).
    Where nothing is left beyond the diffuse part checkBSDF prints the Lambertian fraction
    unscaled in that column, followed by "180 deg" (checkBSDF.c detailComponent): then the
    maximum is the Lambertian value."""
    pr = _pyradiance()
    run = subprocess.run([_tool(pr, "checkBSDF"), str(path)], capture_output=True, check=False)
    out: dict[str, float] = {}
    for line in run.stdout.decode("utf-8", "replace").splitlines():
        m = re.match(r"^(Interior Refl|Exterior Refl|Int->Ext Trans|Ext->Int Trans)\t\s*"
                     r"([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)%\s+([\d.]+) deg", line)
        if m:
            lamb = float(m.group(3)) / 100
            out[m.group(1)] = lamb
            out[m.group(1) + " max"] = lamb if m.group(6) == "180" else float(m.group(5)) / 100
    return out


_LOADER = """
import json, sys
from pyradiance import bsdf
req = json.load(sys.stdin)
sd = bsdf.load_file(req["path"])
json.dump({"hemi": [bsdf.direct_hemi(sd, t, 0.0, req["flags"]) for t in req["hemi"]],
           "query": [float(bsdf.query(sd, *q)[1]) for q in req["query"]]}, sys.stdout)
"""


def radiance_reads(path: str | Path, hemi_theta_i_deg: ArrayLike = (),
                   queries: ArrayLike = ()) -> tuple[list[float], list[float]]:
    """What Radiance's BSDF library (pyradiance.bsdf) reads from the XML: ``SDdirectHemi`` of
    all the front reflection (diffuse and not) at each θi (deg, φ = 0), the tree's own sum of
    value × cell projected solid angle in full precision (checkBSDF prints three digits), and
    ``SDevalBSDF`` (CIE Y, sr⁻¹) at each (θin, φin, θout, φout) in degrees, Radiance's frame.

    In a child interpreter: pyradiance 1.3.1's ``load_file`` hands Python the SDData inside
    Radiance's cache (keyed by the path without extension), which Python later frees while the
    cache still lists it (a second load in the same process crashed), and ``free`` frees it
    twice."""
    req = {"path": str(Path(path).resolve()), "flags": REFLECTION,
           "hemi": [float(t) for t in np.atleast_1d(np.asarray(hemi_theta_i_deg, float))],
           "query": np.asarray(queries, float).reshape(-1, 4).tolist()}
    _pyradiance()
    run = subprocess.run([sys.executable, "-c", _LOADER], input=json.dumps(req).encode(),
                         capture_output=True, check=False)
    if run.returncode != 0:
        msg = run.stderr.decode("utf-8", "replace").strip().splitlines()
        raise ConfigurationError(f"pyradiance.bsdf could not read {path}: "
                                 f"{msg[-1] if msg else run.returncode}",
                                 field="--format", value="lbnl-xml")
    got = json.loads(run.stdout)
    return [float(v) for v in got["hemi"]], [float(v) for v in got["query"]]


def _provenance(points: list[PointRecord]) -> Provenance:
    from .exports import HemisphereInterpolant, _hemisphere_cells, tis_shares

    parts = []
    by: dict[tuple[float, float], list[PointRecord]] = {}
    for p in points:
        by.setdefault((round(p.theta_i, 9), round(p.phi_i, 9)), []).append(p)
    for (_, phi_i), pts in sorted(by.items()):
        interp = HemisphereInterpolant([p.theta_s for p in pts], [p.phi_s - phi_i for p in pts],
                                       [p.bsdf for p in pts])
        tis, shares = tis_shares(interp, 90, 180)
        T, P, _ = _hemisphere_cells(45, 90)
        code = interp.classify(T, P)
        counts = (len(pts), int(np.sum(code == INTERPOLATED)), int(np.sum(code == EXTRAPOLATED)))
        parts.append((Provenance(FILL, counts, shares, shares[EXTRAPOLATED], "directions"),  # type: ignore[arg-type]
                      tis))
    return combine(parts, FILL, "measured points + 2°x4° hemisphere cells")


def write_lbnl_export(store: RunStore, path: str | Path | None = None, *,
                      phase: str = "acquire", max_extrapolated: float | None = None):  # type: ignore[no-untyped-def]
    """The run's points of ``phase`` as ``<phase>.xml`` (tensor tree) and its ``.meta.json``
    (checkBSDF's figures, the hemispherical reflectance per tree incidence, the tree's
    incidences outside the measured θi); refused (nothing written) beyond ``max_extrapolated``."""
    from .exports import (
        ALL_PHASES,
        _output,
        lbnl_xml_metadata,
        merged_points,
        write_with_metadata,
    )

    points = merged_points([store])[0][1] if phase == ALL_PHASES else store.points(phase)
    if not points:
        raise ConfigurationError("no points to export", field="points")
    prov = _provenance(points)
    check_extrapolated(prov, max_extrapolated, "lbnl-xml")
    name = str(store.metadata.get("sample", {}).get("id", "") or "sample")
    # the E2387 items and the points with u(BSDF) as a comment after the declaration: the
    # file checked below is the file written
    data, e2387 = lbnl_xml_metadata(store, points, xml_bytes(points, name))
    grid = TreeGrid.of(ORDER)
    theta_deg = np.degrees(grid.theta_i)
    with tempfile.TemporaryDirectory(prefix="bsdf-xml-") as tmp:
        probe = Path(tmp) / "x.xml"
        probe.write_bytes(data)
        checked = check_bsdf(probe)
        hemi, _ = radiance_reads(probe, theta_deg)
    out, inside = _output(store, path, f"{phase}.xml", False)
    return write_with_metadata(out, inside, data, "lbnl-xml", prov, max_extrapolated, {
        "run": store.run_id, "checkBSDF": checked,
        "tensor_tree": {"order": ORDER, "cull_percentile": CULL_PCT,
                        "incidences_outside_measured_theta_i":
                            IncidenceInterpolant(points).extrapolated_incidences(grid),
                        "of": len(grid.theta_i)},
        "hemispherical_reflectance": [{"theta_i_deg": round(float(t), 4), "value": h}
                                      for t, h in zip(theta_deg, hemi, strict=True)],
        "component": "Radiance front reflection = XML Reflection Back = checkBSDF Interior "
                     "Refl"}, e2387=e2387)
