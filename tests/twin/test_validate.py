"""validate table2 / lambertian run the sequencer's phases on the twin and reproduce the paper;
the calibrate phase reports the error of the correction it keeps, measured again."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bsdf_instrument.cli.main import main
from bsdf_instrument.orientation_stats import component_rms_arcsec
from sim.twin import validate
from sim.twin.profile import shipped_profiles

PAPER = {"csl-twin-config1": (383.9, 11.8), "csl-twin-config2": (393.9, 14.2)}
#: fields of the Must-show test: enough for the RMS over fields to settle within the bands
#: (each field's error is one draw of a spread-out distribution), few enough to stay fast
FIELDS = 100


@pytest.mark.slow
@pytest.mark.parametrize("profile", shipped_profiles(), ids=["config1", "config2"])
def test_table2_through_the_phases_reproduces_the_paper(profile: object) -> None:
    r = validate.table2(profile, FIELDS, seed=0)
    before, after = PAPER[r["name"]]
    assert r["fields"] == FIELDS
    assert abs(r["before_arcsec"] / before - 1) <= 0.15, r
    assert abs(r["after_arcsec"] / after - 1) <= 0.20, r
    assert r["ratio"] == pytest.approx(r["before_arcsec"] / r["after_arcsec"])
    # the truth the twin's observer stored beside the measurements: close to the measured
    assert abs(r["after_true_arcsec"] / r["after_arcsec"] - 1) <= 0.25, r
    assert abs(r["before_true_arcsec"] / r["before_arcsec"] - 1) <= 0.02, r


def test_cli_json_shape_and_run_dir(tmp_path: object, capsys: pytest.CaptureFixture[str]
                                    ) -> None:
    prof = str(shipped_profiles()[0])
    assert main(["validate", "table2", "--profile", prof, "--fields", "12", "--json",
                 "--run-dir", str(tmp_path)]) == 0
    (c,) = json.loads(capsys.readouterr().out)["configs"]
    for key in ("name", "before_arcsec", "after_arcsec", "ratio", "predicted_after_arcsec",
                "fields", "before_true_arcsec", "after_true_arcsec", "before_tilt_arcsec",
                "after_tilt_arcsec", "terms_arcsec"):
        assert key in c
    runs = list(tmp_path.iterdir())  # type: ignore[attr-defined]
    assert len(runs) == 1 and (runs[0] / "run.sqlite").is_file()


@pytest.mark.slow
@pytest.mark.parametrize("override", [{"tracker.sigma_m": 25e-6},
                                      {"robot.repeat_rot_arcsec": 3.0}])
def test_after_follows_the_analytic_prediction(override: dict[str, float]) -> None:
    r = validate.table2(shipped_profiles()[0], 80, seed=3, overrides=override)
    assert abs(r["after_arcsec"] / r["predicted_after_arcsec"] - 1) <= 0.2, r
    assert abs(r["after_true_arcsec"] / r["predicted_after_true_arcsec"] - 1) <= 0.2, r


def test_calibrate_reports_the_kept_correction_measured_again() -> None:
    """With a tolerance the tries often meet and up to 4 tries, the best measured try is
    selection-biased low; the phase's reported error is the re-measurement, which agrees with
    the truth the twin knows, and is the table's kept error."""
    def make(f: np.ndarray) -> list[dict[str, object]]:
        return [{"characterise": {}}, {"calibrate": {"fields": validate._deg(f),
                                                     "tolerance_arcsec": 20.0,
                                                     "max_iterations": 3}}]

    run = validate.run_phases(shipped_profiles()[0], make, 60, seed=5)
    ver = next(it for it in run.iterations if it.get("verification"))
    reported = run.summary["orientation_after_arcsec"]
    selected = run.summary["orientation_after_selected_arcsec"]
    rows = sorted(ver["details"], key=lambda r: r["field_index"])
    measured = np.array([r["error_s0_rad"] for r in rows])
    assert reported == pytest.approx(component_rms_arcsec(measured))
    D = validate.plan_fields(run.characterisation, run.fields).s3_rotation_s0
    true = component_rms_arcsec(validate._true_errors(run, rows, D))
    assert selected < 0.9 * reported  # the selection bias the re-measurement removes
    assert abs(reported / true - 1) <= 0.2, (reported, true, selected)


@pytest.mark.slow
def test_lambertian_observed_matches_the_error_model(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", "lambertian", "--fields", "60", "--json"]) == 0
    cases = json.loads(capsys.readouterr().out)["cases"]
    assert len(cases) == 4
    for c in cases:
        assert c["points"] == 60
        assert abs(c["observed_rel_error"] / c["predicted_rel_error"] - 1) <= 0.35, c
    unc = [c for c in cases if c["name"].endswith("/uncompensated")]
    comp = [c for c in cases if c["name"].endswith("/compensated")]
    assert all(u["observed_rel_error"] > 10 * k["observed_rel_error"]
               for u, k in zip(unc, comp, strict=True))


def test_prediction_moves_with_the_parameters() -> None:
    from sim.twin.physics import Twin

    base = Twin.from_profile(shipped_profiles()[0])
    noisy = Twin.from_profile(shipped_profiles()[0], {"tracker.sigma_m": 40e-6})
    assert validate.predict(noisy).after_measured > 1.5 * validate.predict(base).after_measured


def test_bad_override_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["validate", "table2", "--set", "tracker.nope=1"]) == 2
    assert "tracker.nope" in capsys.readouterr().err
    assert main(["validate", "table2", "--set", "tracker.sigma_m=abc"]) == 2


def test_validate_honours_the_beam_break_probability(tmp_path: object) -> None:
    """A twin whose tracker loses the beam: validate runs it like a run — the breaks are
    retried (and recorded) by the phases' fault handling, the figures still come out."""
    import sqlite3
    from pathlib import Path

    out = Path(str(tmp_path)) / "run"
    r = validate.table2(shipped_profiles()[0], 12, seed=0,
                        overrides={"tracker.beam_break_prob": 0.1}, run_dir=out)
    assert r["run_dir"] == str(out)
    log = (out / "log.jsonl").read_text(encoding="utf-8")
    with sqlite3.connect(out / "run.sqlite") as db:
        kinds = {k for (k,) in db.execute("SELECT DISTINCT kind FROM events")}
    assert "beam" in log and "fault_recovered" in kinds, kinds
    assert r["after_arcsec"] < 30 < r["before_arcsec"]
