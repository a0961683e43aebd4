"""LBNL BSDF XML: a twin Lambertian's hemispherical reflectance and a twin lobe sample's values
read back from the tensor tree by Radiance's own loader (checkBSDF, pyradiance.bsdf)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from drivers.errors import ConfigurationError
from sim.twin.optics import lambertian_lobe

from .conftest import fill

pytest.importorskip("pyradiance", reason="the lbnl-xml export needs the optics extra "
                    "(pyradiance)")

RHO = 0.8
THETA_I = [0, 15, 30, 45, 60, 75]
THETA_S = np.arange(0, 86, 5.0)
PHI_S = np.arange(0, 360, 15.0)


def test_lambertian_xml_reads_back_rho_through_radiance(new_store, capsys) -> None:  # type: ignore[no-untyped-def]
    """ρ = 0.8 at θi 0–75° → `export --format lbnl-xml` → Radiance's SDdirectHemi at every
    incidence of the tree within 1 % of ρ (pabopto2bsdf → bsdf2ttree gave 0.835), checkBSDF's
    Lambertian 80.0 %, front reflection only, labelled WINDOW's "Reflection Back"."""
    from bsdf_instrument.cli.main import main
    from bsdf_instrument.lbnl_xml import TreeGrid, check_bsdf, radiance_reads

    store = new_store()
    fill(store, lambda ti, ts, ph: np.full(np.shape(ts), RHO / math.pi), THETA_I, THETA_S, PHI_S)
    capsys.readouterr()
    assert main(["export", str(store.run_dir), "--format", "lbnl-xml"]) == 0
    out, err = capsys.readouterr()
    xml = Path(out.strip())
    body = xml.read_bytes()
    assert xml.name == "acquire.xml" and body.startswith(b"<?xml")
    assert b"<WavelengthDataDirection>Reflection Back</WavelengthDataDirection>" in body
    assert b"Reflection Front" not in body and b"Transmission" not in body
    grid = TreeGrid.of()
    hemi, _ = radiance_reads(xml, np.degrees(grid.theta_i))
    assert hemi == pytest.approx([RHO] * len(hemi), rel=0.01)
    checked = check_bsdf(xml)
    assert checked["Interior Refl"] == pytest.approx(RHO, abs=0.0005)
    assert checked["Interior Refl max"] == pytest.approx(RHO, abs=0.0005)
    assert checked["Exterior Refl"] == 0.0 and checked["Int->Ext Trans"] == 0.0
    meta = json.loads(Path(f"{xml}.meta.json").read_text())
    assert meta["checkBSDF"] == checked
    assert [h["value"] for h in meta["hemispherical_reflectance"]] == hemi
    assert meta["tensor_tree"]["incidences_outside_measured_theta_i"] == int(
        np.sum(grid.theta_i > math.radians(75)))
    assert "TIS from measured" in err
    # the E2387 block in the metadata and, as a comment the tools skip, in the XML itself
    assert meta["e2387"]["uncertainty"] and meta["e2387"]["sample"]
    head = body[:body.index(b"<WindowElement")]
    assert b"<!--" in head and b"u_bsdf_sr-1" in head


def test_lobe_xml_returns_the_exports_values_at_cell_centres(new_store, capsys) -> None:  # type: ignore[no-untyped-def]
    """The twin's lambertian_lobe (ρ 0.98, peak 0.5 sr⁻¹, σ 10°) → XML → pyradiance.bsdf.query
    at 20 cell centres (seeded) equals the export's own interpolant there to 1e-3; nothing on
    the back side. Between cell centres the tree is piecewise constant: the figures printed."""
    from bsdf_instrument.lbnl_xml import IncidenceInterpolant, TreeGrid, radiance_reads, xml_bytes

    truth = lambertian_lobe(0.98, 0.5, math.radians(10.0))
    store = new_store()
    fill(store, lambda ti, ts, ph: truth(ti, 0.0 * ti, ts, ph), THETA_I, THETA_S, PHI_S)
    points = store.points("acquire")
    xml = Path(store.run_dir) / "lobe.xml"
    xml.write_bytes(xml_bytes(points, "lobe"))
    own, grid = IncidenceInterpolant(points), TreeGrid.of()
    rng = np.random.default_rng(17)
    cells, want = [], []
    for ix, ox, oy in zip(rng.integers(0, 32, 20), rng.integers(0, 64, 20),
                          rng.integers(0, 64, 20), strict=True):
        ti, x, y = grid.theta_i[ix], grid.out_x[ox, oy], grid.out_y[ox, oy]
        ts, po = math.asin(min(1.0, math.hypot(x, y))), math.atan2(y, x)
        cells.append((math.degrees(ti), 180.0, math.degrees(ts), math.degrees(po)))
        want.append(float(own(ti, ts, po - math.pi)))
    # arbitrary directions in the project's frame (Radiance φ = project φ + 90°)
    arb = [(math.radians(rng.uniform(0, 75)), math.radians(rng.uniform(0, 85)),
            rng.uniform(0, 2 * math.pi)) for _ in range(20)]
    back = [(150.0, 0.0, 150.0, 180.0), (30.0, 0.0, 150.0, 180.0)]  # back refl., transmission
    _, got = radiance_reads(xml, (), cells + back + [
        (math.degrees(ti), 90.0, math.degrees(ts), math.degrees(dp) + 90) for ti, ts, dp in arb])
    rel = np.array(got[:20]) / np.array(want) - 1
    assert np.max(np.abs(rel)) < 1e-3
    assert got[20:22] == [0.0, 0.0]
    a = np.abs([(g / float(own(ti, ts, dp)) - 1, g / float(truth(ti, 0.0, ts, dp)) - 1)
                for g, (ti, ts, dp) in zip(got[22:], arb, strict=True)])
    with capsys.disabled():
        print(f"\nlobe XML: cell centres max |rel| {np.max(np.abs(rel)):.1e}; 20 arbitrary "
              f"directions vs own interpolant median {np.median(a[:, 0]):.1e} max "
              f"{np.max(a[:, 0]):.3f}, vs twin truth max {np.max(a[:, 1]):.3f}")


def test_several_incidence_azimuths_are_refused(new_store) -> None:  # type: ignore[no-untyped-def]
    from bsdf_instrument.lbnl_xml import xml_bytes

    points = []
    for phi_i in (0.0, 90.0):
        store = new_store(f"phi{phi_i:g}")
        fill(store, lambda ti, ts, ph: np.full(np.shape(ts), RHO / math.pi), [0, 30],
             THETA_S, PHI_S, phi_i_deg=phi_i)
        points += store.points("acquire")
    with pytest.raises(ConfigurationError, match=r"isotropic tensor tree.*φi = 0, 90°"):
        xml_bytes(points, "two azimuths")
