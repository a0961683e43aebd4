"""Dry run: a whole sequence planned on the nominal characterisation and checked; nothing moves."""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bsdf_instrument import dryrun
from bsdf_instrument import limits as limits_module
from bsdf_instrument.alignment import field_vectors
from bsdf_instrument.dryrun import dry_run, nominal_characterisation
from bsdf_instrument.limits import SafetyLimits, check_plan
from bsdf_instrument.planning import plan_fields

from .bench import DEG, LIMITS_FILE, demo_grid, make_geometry


def test_nominal_characterisation_turns_the_detector_about_the_nominal_axis(geometry) -> None:
    char = nominal_characterisation(geometry)
    t = char.alpha_table
    np.testing.assert_allclose(t.alpha, t.beta, atol=1e-12)  # V_incident ⟂ axis: α(β) = β
    np.testing.assert_allclose(t.v_observation @ geometry.detector_axis_s0, 0.0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(t.v_observation, axis=1), 1.0, atol=1e-15)
    plan = plan_fields(char, demo_grid())
    v_inc, _ = field_vectors(*demo_grid().T)
    got = np.einsum("nij,nj->ni", plan.s3_rotation_s0, v_inc)
    np.testing.assert_allclose(got, np.broadcast_to(geometry.incident_s0, got.shape), atol=1e-9)
    np.testing.assert_allclose(plan.s3_origin_s0, 0.0, atol=1e-15)


def test_crafted_sequence_is_refused_before_motion_with_every_field_named(geometry) -> None:
    d = dict(LIMITS_FILE, stage={"beta_min_deg": -170, "beta_max_deg": 100},
             workspace={"box_s1_m": {"min": [-0.5, 0.3, 0.1], "max": [0.2, 1.3, 1.1]}})
    limits = SafetyLimits.from_dict(d)
    calibrate = np.array([[70, 0, 30, 180], [0, 0, 0, 0], [np.nan, 0, 30, 180]]) * DEG
    acquire = np.array([[45, 0, 20, 180], [30, 0, 80, 180], [0, 0, 40, 180]]) * DEG
    report = dry_run(geometry, limits, [("characterise", None), ("calibrate", calibrate),
                                        ("acquire", acquire)])
    assert not report.ok and report.nominal
    got = {(v.phase, v.index, v.kind) for v in report.violations}
    assert ("calibrate", 1, "alpha_range") in got  # backscatter: α = 0 is not characterised
    assert ("calibrate", 2, "non_finite") in got
    assert ("acquire", 1, "stage_beta") in got  # α = 110°
    assert ("acquire", 2, "workspace_box") in got  # θi = 0: flange +0.25 m along X of S1
    ranks = [["characterise", "calibrate", "acquire"].index(v.phase) for v in report.violations]
    assert ranks == sorted(ranks)  # in the order the run would meet them
    summary = {p.name: p for p in report.phases}
    assert (summary["calibrate"].n_fields, summary["calibrate"].n_planned) == (3, 1)
    assert summary["characterise"].n_planned == len(geometry.characterisation_betas)
    assert summary["acquire"].by_kind["stage_beta"] == 1
    text = report.text()
    assert "acquire field 2 (θi, φi, θs, φs) = (0, 0, 40, 180) deg" in text
    assert "characterise step" in text  # the home pose's stage steps beyond 100°
    out = report.to_dict()
    assert json.loads(json.dumps(out, allow_nan=False))["ok"] is False
    assert len(out["violations"]) == len(report.violations)


def test_unconfigured_limits_are_listed_and_speed_is_checked_when_requested(geometry) -> None:
    report = dry_run(geometry, SafetyLimits(), [("acquire", demo_grid())])
    assert report.ok and report.min_clearance_m is None
    assert "keep_out" in report.unchecked and "not configured" in report.text()
    limits = SafetyLimits.from_dict(LIMITS_FILE)
    slow = dry_run(geometry, limits, [("acquire", demo_grid())], speed_m_s=0.2)
    fast = dry_run(geometry, limits, [("acquire", demo_grid())], speed_m_s=0.5,
                   acceleration_m_s2=0.5)
    assert slow.ok and [v.kind for v in fast.violations] == ["speed"]
    twice = dry_run(geometry, limits, [("acquire", demo_grid()[:3]), ("acquire", demo_grid())])
    assert [(p.name, p.n_planned) for p in twice.phases] == [("acquire", 3), ("acquire#2", 28)]


def test_the_previous_phase_last_pose_is_swept_into_the_next(geometry) -> None:
    # the stage leaves the characterisation at β = 178°, next to where the holder of the first
    # acquisition pose (θi = 0: flange +0.25 m along X) sits; the dry run sees it at the boundary
    limits = SafetyLimits.from_dict(LIMITS_FILE)
    report = dry_run(geometry, limits, [("characterise", None), ("acquire", demo_grid())])
    keep = [v for v in report.violations if v.kind == "keep_out"]
    assert [(v.phase, v.index) for v in keep] == [("acquire", 0)]
    assert "from β = 178 to 10 deg" in keep[0].message
    assert dry_run(geometry, limits, [("acquire", demo_grid())]).ok


def test_a_measured_characterisation_is_used_when_given(geometry) -> None:
    char = nominal_characterisation(geometry)
    limits = SafetyLimits.from_dict(LIMITS_FILE)
    report = dry_run(geometry, limits, [("acquire", demo_grid())], characterisation=char)
    assert not report.nominal and report.ok
    assert report.correction_allowance_m == pytest.approx(0.002 + 600 * math.pi / 648000 * 0.25)


def test_limits_and_dryrun_touch_no_instrument() -> None:
    for module in (limits_module, dryrun):
        tree = ast.parse(Path(module.__file__).read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        outside = {m for m in imported if m and m.split(".")[0] in ("drivers", "sim", "sequences")}
        assert outside <= {"drivers.errors"}, outside


_GEOMETRY = make_geometry()
_CHAR = nominal_characterisation(_GEOMETRY)
_LIMITS = SafetyLimits.from_dict(LIMITS_FILE)
_angle = st.floats(-400, 400, allow_nan=False)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.floats(0, 179), _angle, st.floats(0, 179), _angle),
                min_size=1, max_size=12))
def test_random_fields_give_violations_never_exceptions(rows) -> None:
    fields = np.radians(np.array(rows, float))
    with np.errstate(invalid="raise", divide="raise"):
        report = dry_run(_GEOMETRY, _LIMITS, [("acquire", fields)])
        planned = report.phases[0].n_planned
        for v in report.violations:
            assert math.isfinite(v.value) and math.isfinite(v.limit), v
            assert v.message.startswith(f"acquire field {v.index} ")
        assert all(math.isfinite(m) for m in report.margins.values())
        if planned:
            ok = [v.index for v in report.violations if v.kind == "alpha_range"]
            keep = np.setdiff1d(np.arange(len(fields)), ok)
            direct = check_plan(_LIMITS, plan_fields(_CHAR, fields[keep]), _CHAR)
            assert all(math.isfinite(v.value) for v in direct)
    assert planned + sum(v.kind == "alpha_range" for v in report.violations) == len(fields)
