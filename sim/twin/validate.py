"""The paper's experiments on the twin, through the sequencer's phases.

Both run the phases a ``bsdf-bench run`` runs, on the twin's ``sim`` back ends, with a run
store (:func:`run_phases`: a bench file written from the profile with the ``--set`` overrides,
a sequence of the phases, ``sequences.runner.prepare_new`` — dry run and safety limits
included — and ``execute``). The fields: seeded random ones the arm reaches (±1° for the
correction) that the dry run accepts. Nothing here re-implements a phase; the ground truth comes
from the twin's observer (:mod:`sim.twin.observer`), stored by the phases beside their records.

``table2``: characterise (the tool inferred at home, as a run does), calibrate each field with
one correction (the paper's single iteration; the phase re-applies the kept correction and
measures it again). The statistic (Table 2): the rotation vector of R·R_desired⁻¹ resolved on
the S0 axes, RMS over the three components and all fields, arcsec — "before" the theoretical
alignment's, "after" the kept correction's re-measurement, both *measured* (tracker) like the
paper's, plus the *true* values against the desired pose on the true S0 axes. Beside it the
analytic prediction from the twin's parameters (docs/twin.md derives it):

    after_measured² = 2·σ_rep² + 2·σ_S3² + Δ_sys²
    after_true²     = 2·σ_rep² + σ_S3² + σ_S0² + Δ_sys²
    before²         = σ_sys² + 2·σ_rep² + 2·σ_S3²      (arm; σ_sys after the home-inferred tool)

``lambertian``: a Lambertian sample at θi = θs = 70°, acquired by the acquire phase without
(``calibration: none``) and with the compensation table; the observed relative BSDF error
beside the error model's prediction from the parameters alone (eq. 4 for a constant BSDF,
signal noise in quadrature).

Twin time passes as in a run (source drift included); a broken beam (``tracker.beam_break_prob``)
is handled as the phases handle it (retried, then the run faults and validate says so).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from bsdf_instrument.alignment import field_alpha
from bsdf_instrument.error_model import (
    angle_error,
    characterisation_error,
    lambertian_relative_error,
    relative_bsdf_error,
)
from bsdf_instrument.frames import frame_orientation_sigma
from bsdf_instrument.orientation_stats import component_rms_arcsec
from bsdf_instrument.planning import Characterisation, plan_fields
from bsdf_instrument.rotations import orientation_error
from bsdf_instrument.units import ARCSEC
from sim.twin.params import TwinParams
from sim.twin.physics import Twin, nominal_characterisation, random_fields

Arr = NDArray[np.float64]


def _fields(twin: Twin, char: Characterisation, n: int, seed: int) -> Arr:
    """``n`` seeded random fields in the characterised α range that the arm reaches on its
    branch (with a margin for the correction: the corrected command must be reachable too)."""
    a = char.alpha_table.alpha
    margin = math.radians(0.5)
    rng = np.random.default_rng(seed)
    theta = math.radians(twin.params.robot.workspace_theta_max_deg)
    f = random_fields(rng, n, theta, (a.min() + margin, a.max() - margin))
    if twin.arm_setup is None:
        return f
    out = np.empty((0, 4))
    for _ in range(100):
        out = np.vstack([out, f[reachable(twin, char, f)]])
        if len(out) >= n:
            return out[:n]
        f = random_fields(rng, 2 * n, theta, (a.min() + margin, a.max() - margin))
    raise ValueError(f"the arm reaches only {len(out)} of the random fields on its branch")


def reachable(twin: Twin, char: Characterisation, fields: Arr) -> NDArray[np.bool_]:
    """Fields whose planned flange pose the arm reaches on its branch, also turned by ±1° about
    each axis (a correction moves the command by a few hundred arcsec). All, without an arm."""
    if twin.arm_setup is None:
        return np.ones(len(fields), bool)
    plan = plan_fields(char, fields)
    R, t = plan.flange_rotation_s1, plan.flange_translation_s1
    home = twin.arm_setup.home_joints
    ok = twin.command_joints(R, t, home)[1]
    for axis in np.vstack([np.eye(3), -np.eye(3)]):
        dR = Rotation.from_rotvec(math.radians(1.0) * axis).as_matrix()
        ok &= twin.command_joints(dR @ R, t, home)[1]
    return ok


# -- the analytic prediction --------------------------------------------------------------------
@dataclass(frozen=True)
class Prediction:
    """Per-component 1σ terms (arcsec) and the predicted statistics."""

    repeat: float
    s3_fit: float
    s0_fit: float
    s1_fit: float
    tool: float
    systematic: float
    systematic_change: float
    before: float
    after_measured: float
    after_true: float


def _fit_sigma(layout: Arr, sigma_m: float) -> float:
    return float(np.sqrt(np.mean(frame_orientation_sigma(layout, sigma_m) ** 2)) / ARCSEC)


def predict(twin: Twin) -> Prediction:
    """Table 2's before/after from the twin's parameters alone (no simulation)."""
    p, g = twin.params, twin.geometry
    s = p.tracker.sigma_m
    rep = p.robot.repeat_rot_arcsec
    s3 = _fit_sigma(g.layouts["S3"].coords, s)
    s0 = _fit_sigma(g.layouts["S0"].coords, s)
    s1 = _fit_sigma(g.layouts["S1"].coords, s)
    tool = p.frames.tool_rot_arcsec
    sys_ = p.robot.systematic_rot_arcsec
    if twin.arm is not None:
        # the arm's size is the error after a characterisation that infers the tool at home
        # (sim/twin/arm.py): the tool's own error is inside it; the home move's repeat error
        # and S3 fit error enter the inferred tool, this move's and this fit's the measurement
        before = math.sqrt(sys_**2 + 2 * rep**2 + 2 * s3**2)
    else:  # the field model's size is the absolute error (nominal tool): see docs/twin.md
        before = math.sqrt(sys_**2 + rep**2 + tool**2 + s1**2 + s3**2)
    if twin.robot_model is not None:
        lever = float(np.linalg.norm(g.tool.origin))
        d_pos = math.hypot(p.robot.systematic_pos_m, lever * before * ARCSEC)
        dsys = math.sqrt(twin.robot_model.rot_field.gradient_variance(before * ARCSEC, d_pos)
                         ) / ARCSEC
    else:
        dsys = arm_systematic_change(twin, before * ARCSEC) / ARCSEC
    after_m = math.sqrt(2 * rep**2 + 2 * s3**2 + dsys**2)
    after_t = math.sqrt(2 * rep**2 + s3**2 + s0**2 + dsys**2)
    return Prediction(rep, s3, s0, s1, tool, sys_, dsys, before, after_m, after_t)


def arm_systematic_change(twin: Twin, d_rot_rms: float, n: int = 512, seed: int = 7) -> float:
    """RMS per component (rad) of the change of the arm's systematic rotation error when the
    command turns by a random small rotation of RMS component ``d_rot_rms`` about the sample
    (the flange moving by lever × the rotation): the arm's Δ_sys, evaluated on seeded workspace
    fields (the arm's error is a function of the joints, not a closed form of the pose)."""
    assert twin.arm is not None
    rng = np.random.default_rng(seed)
    char = nominal_characterisation(twin.geometry)
    a = char.alpha_table.alpha
    f = random_fields(rng, n, math.radians(twin.params.robot.workspace_theta_max_deg),
                      (a.min(), a.max()))
    plan = plan_fields(char, f)
    R, t = plan.flange_rotation_s1, plan.flange_translation_s1
    w = rng.normal(scale=d_rot_rms, size=(n, 3))
    dR = Rotation.from_rotvec(w).as_matrix()
    tool = R @ twin.geometry.tool.origin  # sample centre from the flange, S1
    t2 = t + tool - np.einsum("nij,nj->ni", dR, tool)  # turn about the sample centre
    w1, _, ok1 = twin.arm.systematic(R, t)
    w2, _, ok2 = twin.arm.systematic(dR @ R, t2)
    ok = ok1 & ok2
    return float(np.sqrt(np.mean((w2[ok] - w1[ok]) ** 2))) if ok.any() else 0.0


# -- the phases on the twin ----------------------------------------------------------------------
#: calibrate for Table 2: one correction per field (the paper's single iteration): a tolerance
#: no move reaches (the smallest a sequence takes), one iteration; the phase then re-measures the
#: kept correction
ONE_ITERATION = {"tolerance_arcsec": 0.1, "max_iterations": 1}
#: readings of the Lambertian acquisitions (each point, and the reference and dark)
N_READ, NPLC = 10, 10.0


@dataclass(frozen=True, eq=False)
class PhaseRun:
    """What a validation run through the sequencer left in its store."""

    name: str
    run_dir: Path | None
    twin: Twin  # the run's own twin (built by the runner from the written bench file)
    characterisation: Characterisation
    fields: Arr
    iterations: list[dict[str, Any]]
    points: dict[str, list[Any]]
    summary: dict[str, Any]


def bench_data(profile: str | Path, overrides: dict[str, Any] | None = None,
               lambertian: bool = False) -> tuple[Any, dict[str, Any]]:
    """(loaded profile, the content of a bench file with its ``twin:`` section overridden): the
    S3 SMRs of the geometry follow the twin's sample layout (the tracker aims at them)."""
    from bsdf_instrument.config import load_bench
    from sim.twin.params import from_bench
    from sim.twin.physics import sample_layout

    bench = load_bench(Path(profile))
    bench.require("geometry", "optics")
    params = from_bench(bench).with_overrides(dict(overrides or {}))
    if lambertian:
        params = params.with_overrides({"sample.model": "lambertian"})
    data = json.loads(json.dumps(bench.data, default=list))
    data.pop("extends", None)
    data["twin"] = params.to_mapping()
    layout = sample_layout(params.sample.smr_spacing_m, params.sample.smr_layout)
    data["geometry"]["smrs"]["S3"] = {n: [float(x) for x in c]
                                      for n, c in zip(layout.names, layout.coords, strict=True)}
    return bench, data


def _sequence(name: str, phases: list[dict[str, Any]]) -> dict[str, Any]:
    return {"name": name, "sample": {"id": f"VALIDATE-{name.upper()}",
                                     "description": "bsdf-bench validate on the twin"},
            "operator": "bsdf-bench validate", "phases": phases}


def _deg(fields: Arr) -> list[list[float]]:
    return [[float(v) for v in row] for row in np.degrees(fields)]


def _write(folder: Path, bench: dict[str, Any], sequence: dict[str, Any]) -> tuple[Path, Path]:
    b, s = folder / "bench.yaml", folder / "sequence.yaml"
    b.write_text(json.dumps(bench, indent=1), encoding="utf-8")  # JSON is YAML
    s.write_text(json.dumps(sequence, indent=1), encoding="utf-8")
    return b, s


def safe_fields(folder: Path, bench: dict[str, Any], fields: Arr, n: int,
                make: Any) -> Arr:
    """The first ``n`` of ``fields`` whose moves the run's dry run accepts (the safety limits
    and the arm's joint checks, as ``bsdf-bench run`` checks them): fields a violation names
    are dropped and the rest checked again. ``make(fields)`` → the sequence's phases."""
    from bsdf_instrument.config import load_bench, load_sequence
    from sequences.preflight import preflight

    keep = np.asarray(fields, float)
    for _ in range(10):
        cand = keep[:n]
        b, s = _write(folder, bench, _sequence("check", make(cand)))
        report = preflight(load_bench(b), load_sequence(s))
        bad = {int(v.index) for v in report.violations if v.index is not None}
        if not report.violations:
            if len(cand) < n:
                raise ValueError(f"only {len(cand)} of the drawn fields pass the safety limits")
            return cand
        if not bad:
            raise ValueError(f"the dry run refuses the validation sequence: "
                             f"{report.violations[0].message}")
        drop = np.zeros(len(keep), bool)
        drop[sorted(i for i in bad if i < len(keep))] = True
        keep = keep[~drop]
    raise ValueError("no set of fields passes the safety limits")


def execute_on_twin(folder: Path, bench: dict[str, Any], sequence: dict[str, Any],
                    run_dir: str | Path | None, *, seed: int | None = None,
                    observers: tuple[Any, ...] = ()) -> tuple[Any, Any, Path]:
    """``bsdf-bench run`` of the ``sequence`` content on the ``bench`` content (written into
    ``folder``), the run store in ``run_dir`` (``folder/run`` when None), with ``observers``
    made from the run's twin (``make(twin)``) attached to its context. Returns (outcome, twin,
    run folder); RuntimeError naming the run folder when the run does not finish."""
    import io

    from sequences import runner

    b, s = _write(folder, bench, sequence)
    out = Path(run_dir) if run_dir is not None else folder / "run"
    prepared = runner.prepare_new(s, b, out, seed=seed, progress_stream=io.StringIO())
    ctx = prepared.sequencer.context
    ctx.observers.extend(make(ctx.twin) for make in observers)
    outcome = runner.execute(prepared, console=None)
    if outcome.state != "finished":
        raise RuntimeError(f"the validation run on {bench.get('name', 'the twin')} ended "
                           f"{outcome.state}: {outcome.error} (run folder {out})")
    return outcome, ctx.twin, out


def run_phases(profile: str | Path, make: Any, n_fields: int, seed: int,
               overrides: dict[str, Any] | None = None, run_dir: str | Path | None = None,
               lambertian: bool = False, theta_deg: float | None = None) -> PhaseRun:
    """``bsdf-bench run`` of the phases ``make(fields)`` on the twin of ``profile`` (its
    ``twin:`` section with ``overrides``), on ``n_fields`` seeded random fields the arm reaches
    and the dry run accepts (``theta_deg``: θi = θs fixed, random φ), with a run store in
    ``run_dir`` (a temporary folder, removed after, when None)."""
    import tempfile

    from bsdf_instrument.store import RunStore

    bench, data = bench_data(profile, overrides, lambertian)
    scratch = Twin(bench.geometry, bench.optics, TwinParams.from_mapping(data["twin"]),
                   name=bench.name, arm=bench.arm)
    char = nominal_characterisation(scratch.geometry)
    m = n_fields + max(10, n_fields // 2)
    drawn = (_fields(scratch, char, m, seed) if theta_deg is None
             else _fixed_theta_fields(scratch, char, m, seed, theta_deg))
    with tempfile.TemporaryDirectory(prefix="bsdf-validate-") as tmp:
        folder = Path(tmp)
        fields = safe_fields(folder, data, drawn, n_fields, make)
        name = str(data.get("name", bench.name))
        outcome, twin, out = execute_on_twin(folder, data, _sequence("validate", make(fields)),
                                             run_dir)
        store = RunStore.open(out, read_only=True)
        try:
            char_d = store.load_characterisation()
            cal = store.load_calibration()
            points = {k: store.points(phase=k) for k in ("acquire", "acquire-2")}
        finally:
            store.close()
    assert cal is not None and char_d
    return PhaseRun(name, Path(run_dir) if run_dir is not None else None, twin,
                    Characterisation.from_dict(char_d), fields, list(cal[1]), points,
                    dict(outcome.summary))


def _fixed_theta_fields(twin: Twin, char: Characterisation, n: int, seed: int,
                        theta_deg: float) -> Arr:
    """``n`` seeded fields θi = θs = ``theta_deg`` with random φi, φs, inside the characterised
    α range and reachable by the arm."""
    rng = np.random.default_rng(seed + 1)
    th = math.radians(theta_deg)
    a = char.alpha_table.alpha
    fields = np.empty((0, 4))
    for _ in range(100):
        phi = rng.uniform(0, 2 * np.pi, size=(4 * n, 2))
        f = np.column_stack([np.full(len(phi), th), phi[:, 0], np.full(len(phi), th), phi[:, 1]])
        al = field_alpha(*f.T)
        f = f[(al > a.min() + 0.01) & (al < a.max() - 0.01)]
        fields = np.vstack([fields, f[reachable(twin, char, f)]])
        if len(fields) >= n:
            return fields[:n]
    raise ValueError(f"the arm reaches only {len(fields)} fields at θ = {theta_deg}°")


def _calibrate_phase(fields: Arr) -> dict[str, Any]:
    return {"calibrate": {"fields": _deg(fields), **ONE_ITERATION}}


def _true_errors(run: PhaseRun, rows: list[dict[str, Any]], D: Arr) -> Arr:
    """True orientation errors (N, 3) rad of the rows' S3 placements against the desired
    orientation on the *true* S0 axes (the S0 fit error included, as the paper's S0 is the
    one its tracker fitted)."""
    R = np.array([r["truth"]["s3_rotation_s0"] for r in rows], float)
    return orientation_error(R, D)


def _tilts(omega: Arr) -> list[float]:
    """RMS tilt (arcsec) of each S3 axis for error vectors ω: |ω × e_k| = √(|ω|² − ω_k²)."""
    w2 = np.sum(omega**2, axis=1, keepdims=True)
    return [float(v) for v in np.sqrt(np.mean(w2 - omega**2, axis=0)) / ARCSEC]


def _by_field(rows: list[dict[str, Any]], n: int) -> list[dict[str, Any]]:
    out: list[dict[str, Any] | None] = [None] * n
    for r in rows:
        out[int(r["field_index"])] = r
    assert all(r is not None for r in out)
    return [r for r in out if r is not None]


def table2_rows(run: PhaseRun) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(theoretical alignment rows, kept-correction verification rows) of the calibrate phase,
    in field order."""
    first = next(it for it in run.iterations if int(it["iteration"]) == 0)
    ver = next(it for it in run.iterations if it.get("verification"))
    n = len(run.fields)
    return _by_field(first["details"], n), _by_field(ver["details"], n)


# -- Table 2 ------------------------------------------------------------------------------------
def table2(profile: str | Path, n_fields: int = 200, seed: int = 0,
           overrides: dict[str, Any] | None = None, run_dir: str | Path | None = None
           ) -> dict[str, Any]:
    """Table 2 through the sequencer: characterise, then calibrate ``n_fields`` seeded random
    fields with one correction each; "before" is the theoretical alignment's error, "after"
    the kept correction's, re-applied and measured (both with the tracker, as the paper's; the
    truth beside). A JSON-safe dict (arcsec)."""
    run = run_phases(profile, lambda f: [{"characterise": {}}, _calibrate_phase(f)], n_fields,
                     seed, overrides, run_dir)
    before_rows, after_rows = table2_rows(run)
    D = plan_fields(run.characterisation, run.fields).s3_rotation_s0
    om_b = np.array([r["error_s0_rad"] for r in before_rows], float)
    om_a = np.array([r["error_s0_rad"] for r in after_rows], float)
    before, after = component_rms_arcsec(om_b), component_rms_arcsec(om_a)
    pred = predict(run.twin)
    out = {
        "name": run.name,
        "fields": len(run.fields),
        "before_arcsec": before,
        "after_arcsec": after,
        "ratio": before / after,
        "predicted_after_arcsec": pred.after_measured,
        "predicted_before_arcsec": pred.before,
        "before_true_arcsec": component_rms_arcsec(_true_errors(run, before_rows, D)),
        "after_true_arcsec": component_rms_arcsec(_true_errors(run, after_rows, D)),
        "predicted_after_true_arcsec": pred.after_true,
        "before_tilt_arcsec": _tilts(om_b),
        "after_tilt_arcsec": _tilts(om_a),
        "terms_arcsec": dataclasses.asdict(pred),
        "seed": seed,
        "statistic": "measured (tracker), rotation vector of R·R_des⁻¹ on S0 axes, RMS over "
                     "components and fields; the phases of bsdf-bench run (characterise, "
                     "calibrate with one correction, the kept correction re-measured)",
    }
    if run.run_dir is not None:
        out["run_dir"] = str(run.run_dir)
    return out


# -- Lambertian BSDF error ------------------------------------------------------------------------
def _acquire(fields: Arr, calibration: str) -> dict[str, Any]:
    return {"acquire": {"fields": _deg(fields), "samples": N_READ, "nplc": NPLC,
                        "calibration": calibration, "reference": {"samples": N_READ},
                        "dark": {"samples": N_READ}}}


def signal_noise_rel(twin: Twin, theta: float, n_read: int = N_READ, nplc: float = NPLC
                     ) -> float:
    """Relative 1σ of one BSDF value from the parameters: the scattered and dark readings'
    noise at the scattered signal's range, the reference's at its own, the source noise of the
    scattered and reference means."""
    p = twin.params
    src = twin.source_signal(twin.t0)
    i_scat = src * twin.optics.omega_det_sr * math.cos(theta) * p.sample.reflectance / math.pi
    s_scat = twin.reading.sigma(twin.reading.auto_range(i_scat), nplc) / math.sqrt(n_read)
    s_src = twin.reading.sigma(twin.reading.auto_range(src), nplc) / math.sqrt(n_read)
    src_noise = p.source.noise_rel / math.sqrt(n_read)
    return math.sqrt(2 * (s_scat / i_scat) ** 2 + 2 * src_noise**2 + (s_src / src) ** 2)


def lambertian(profile: str | Path, n_fields: int = 200, seed: int = 0,
               overrides: dict[str, Any] | None = None, run_dir: str | Path | None = None,
               theta_deg: float = 70.0) -> dict[str, Any]:
    """BSDF relative error of a Lambertian sample at θi = θs = ``theta_deg`` through the
    sequencer: characterise, calibrate the fields (one correction each), acquire them without
    compensation (``calibration: none``) and with it (``this``). Observed: RMS of
    BSDF/true − 1 of the stored points (the truth from the twin's observer). Predicted from the
    model's inputs alone: the predicted per-component orientation error (:func:`predict`:
    before, and after_true — the acquisition move re-applies the kept correction), with the
    characterisation error by eq. 19, through eq. 4 for a constant BSDF, and the signal noise
    of the parameters in quadrature; no draw of the run enters it."""
    def make(f: Arr) -> list[dict[str, Any]]:
        return [{"characterise": {}}, _calibrate_phase(f), _acquire(f, "none"),
                _acquire(f, "this")]

    run = run_phases(profile, make, n_fields, seed, overrides, run_dir, lambertian=True,
                     theta_deg=theta_deg)
    twin = run.twin
    th = math.radians(theta_deg)
    p = twin.params
    pred = predict(twin)
    ce = characterisation_error(p.theodolite.sigma_arcsec * ARCSEC, p.tracker.sigma_m,
                                p.theodolite.distance_m, p.tracker.tof_sigma_m,
                                p.theodolite.mirror_distance_m)
    charac = ce.incident_s0  # θi depends on V_incident only (overfilled Lambertian)
    rel_noise = signal_noise_rel(twin, th)
    rho = p.sample.reflectance / math.pi
    before_rows, after_rows = table2_rows(run)
    D = plan_fields(run.characterisation, run.fields).s3_rotation_s0
    measured = {"uncompensated": np.array([r["error_s0_rad"] for r in before_rows]),
                "compensated": np.array([r["error_s0_rad"] for r in after_rows])}
    cases = []
    for name, key, control in (("uncompensated", "acquire", pred.before),
                               ("compensated", "acquire-2", pred.after_true)):
        pts = run.points[key]
        rel = np.array([q.bsdf / q.true_bsdf - 1 for q in pts if q.true_bsdf])
        observed = float(np.sqrt(np.mean(rel**2)))
        d_angle = float(angle_error(control * ARCSEC, charac))  # eq. 19
        eq4 = float(relative_bsdf_error(lambda ti, pi, ts, ps: np.full(np.shape(ti), rho),
                                        th, 0.0, th, 0.0, d_angle, 0.0, d_angle, 0.0))
        cases.append({
            "name": name,
            "observed_rel_error": observed,
            "predicted_rel_error": math.hypot(eq4, rel_noise),
            "predicted_angle_term": eq4,
            "signal_noise_rel": rel_noise,
            "orientation_error_arcsec": component_rms_arcsec(measured[name]),
            "true_orientation_error_arcsec": component_rms_arcsec(_true_errors(
                run, before_rows if name == "uncompensated" else after_rows, D)),
            "incidence_error_arcsec": control,
            "angle_error_arcsec": d_angle / ARCSEC,
            "eq5_rss_rel_error": float(lambertian_relative_error(th, th, d_angle, d_angle, "rss")),
            "eq5_sum_rel_error": float(lambertian_relative_error(th, th, d_angle, d_angle, "sum")),
            "points": len(rel),
        })
    out: dict[str, Any] = {"name": run.name, "theta_deg": theta_deg, "fields": len(run.fields),
                           "seed": seed, "cases": cases}
    if run.run_dir is not None:
        out["run_dir"] = str(run.run_dir)
    return out
