"""validate table2 / lambertian on the twin reproduce the paper and follow the analytic model."""

from __future__ import annotations

import json

import pytest

from bsdf_instrument.cli.main import main
from sim.twin import validate
from sim.twin.physics import Twin
from sim.twin.profile import shipped_profiles

PAPER = {"csl-twin-config1": (383.9, 11.8), "csl-twin-config2": (393.9, 14.2)}


def test_table2_reproduces_the_paper(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", "table2", "--json"]) == 0
    configs = json.loads(capsys.readouterr().out)["configs"]
    assert [c["name"] for c in configs] == list(PAPER)
    for c in configs:
        before, after = PAPER[c["name"]]
        assert abs(c["before_arcsec"] / before - 1) <= 0.15, c
        assert abs(c["after_arcsec"] / after - 1) <= 0.20, c
        assert 25 <= c["ratio"] <= 35, c
        assert c["ratio"] == pytest.approx(c["before_arcsec"] / c["after_arcsec"])


@pytest.mark.parametrize("override", [
    {"tracker.sigma_m": 5e-6}, {"tracker.sigma_m": 25e-6},
    {"robot.repeat_rot_arcsec": 3.0}, {"robot.repeat_rot_arcsec": 15.0},
    {"sample.smr_spacing_m": 0.2}, {"sample.smr_spacing_m": 1.0},
    {"robot.repeat_pos_m": 200e-6},
])
def test_after_follows_the_analytic_prediction(override: dict[str, float]) -> None:
    twin = Twin.from_profile(shipped_profiles()[0], override)
    r = validate.table2(twin, 300, seed=3)
    assert abs(r["after_arcsec"] / r["predicted_after_arcsec"] - 1) <= 0.15, r
    assert abs(r["after_true_arcsec"] / r["predicted_after_true_arcsec"] - 1) <= 0.15, r


def test_prediction_moves_with_the_parameters() -> None:
    base = Twin.from_profile(shipped_profiles()[0])
    noisy = Twin.from_profile(shipped_profiles()[0], {"tracker.sigma_m": 40e-6})
    assert validate.predict(noisy).after_measured > 1.5 * validate.predict(base).after_measured
    r = validate.table2(noisy, 200, seed=1)
    assert r["after_arcsec"] > 1.5 * validate.table2(base, 200, seed=1)["after_arcsec"]


def test_lambertian_observed_matches_the_error_model(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", "lambertian", "--json"]) == 0
    cases = json.loads(capsys.readouterr().out)["cases"]
    assert len(cases) == 4
    for c in cases:
        assert abs(c["observed_rel_error"] / c["predicted_rel_error"] - 1) <= 0.20, c
    unc = [c for c in cases if c["name"].endswith("/uncompensated")]
    comp = [c for c in cases if c["name"].endswith("/compensated")]
    assert all(u["observed_rel_error"] > 10 * k["observed_rel_error"]
               for u, k in zip(unc, comp, strict=True))


def test_bad_override_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", "table2", "--set", "tracker.nope=1"]) == 2
    assert "tracker.nope" in capsys.readouterr().err
    assert main(["validate", "table2", "--set", "tracker.sigma_m=abc"]) == 2
