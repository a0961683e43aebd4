"""Phase ``characterise`` (paper §4): the frames, the detector axis, the vectors, α(β), the tool.

1. robot to home; S0, S1 and S3 (at home) SMRs with the tracker → S0 in T, S1 in S0, the tool;
2. the detector SMR over the characterisation angles β → circle fit: rotation centre and axis;
3. V_incident and V_observation(β) in S0: from the twin's theodolite, or on a real bench from the
   bench's ``characterisation_file`` (see :mod:`sequences.phases.vectors`);
4. :func:`bsdf_instrument.planning.characterise` builds the :class:`Characterisation` (with the
   α(β) table), which is stored in the run at once.

If the run already holds a characterisation (a resumed run), it is reused, not re-measured.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from bsdf_instrument.planning import Characterisation, characterise
from sequences.phases.common import measure_smrs, move_robot, move_stage, require_geometry
from sequences.phases.context import PhaseRef, RunContext
from sequences.phases.vectors import theodolite_vectors


def _summarise(ctx: RunContext, char: Characterisation) -> None:
    ctx.summary["circle_rms_m"] = float(char.circle_rms_m)
    ctx.summary["frame_rms_m"] = {k: float(v) for k, v in char.frame_rms_m.items()}


def run(ctx: RunContext, phase: PhaseRef) -> None:
    stored = ctx.store.load_characterisation()
    if stored:
        ctx.characterisation = Characterisation.from_dict(stored)
        _summarise(ctx, ctx.characterisation)
        ctx.log.info("characterisation_reused", reason="already in this run")
        return
    geometry = require_geometry(ctx)
    samples = int(phase.params.get("smr_samples", 1))
    betas_deg = phase.params.get("betas_deg")
    betas = (np.radians(np.asarray(betas_deg, float)) if betas_deg
             else np.asarray(geometry.characterisation_betas, float))

    vectors = theodolite_vectors(ctx, betas)  # may replace betas (a file gives its own)
    betas = vectors.betas

    move_robot(ctx, geometry.home.rotation, geometry.home.origin)
    frames = {}
    for frame in ("S0", "S1", "S3"):
        layout = geometry.layouts[frame]
        frames[frame] = measure_smrs(ctx, layout.names, geometry.nominal_in_tracker(frame),
                                     samples)
        ctx.log.info("frame_measured", frame=frame, smrs=len(layout.names),
                     sigma_um=1e6 * frames[frame].sigma_m)

    bar = ctx.progress("characterise: detector", len(betas), 0)
    det = np.empty((len(betas), 3))
    axis = geometry.detector_axis_s0
    for k, beta in enumerate(betas):
        move_stage(ctx, float(beta))
        direction = Rotation.from_rotvec(axis * beta).apply(geometry.incident_s0)
        near_s0 = geometry.detector_centre_s0 + geometry.detector_smr_radius_m * direction
        near_t = geometry.s0_in_tracker.to_parent(near_s0[None])
        det[k] = measure_smrs(ctx, (geometry.detector_smr,), near_t, samples).points[0]
        bar.advance()
    bar.close()
    move_stage(ctx, 0.0)

    sigma = float(np.sqrt(np.mean([m.sigma_m**2 for m in frames.values()])))
    char = characterise(
        geometry,
        s0_points=frames["S0"].points,
        s1_points=frames["S1"].points,
        detector_points=det,
        detector_betas=betas,
        s3_home_points=frames["S3"].points,
        incident_s0=vectors.incident_s0,
        observation_s0=vectors.observation_s0,
        sigma_m=sigma,
    )
    ctx.store.save_characterisation(char.to_dict())
    ctx.characterisation = char
    _summarise(ctx, char)
    tilt = np.degrees(np.arccos(np.clip(char.detector_axis_s0 @ axis, -1, 1))) * 3600
    ctx.log.info("characterised", circle_rms_um=1e6 * char.circle_rms_m,
                 frame_rms_um={k: 1e6 * v for k, v in char.frame_rms_m.items()},
                 axis_tilt_arcsec=float(tilt), vectors_from=vectors.source,
                 alpha_range_deg=[float(np.degrees(char.alpha_table.alpha.min())),
                                  float(np.degrees(char.alpha_table.alpha.max()))],
                 tracker_sigma_um=1e6 * sigma, betas=len(betas))
