# CSL BSDF bench twin, configuration 1 (Clermont et al. 2019, Table 1/2: sample SMR spacing 0.6 m).
# A bench file (bsdf_instrument/docs/files.md): every instrument is the in-process twin back end (`sim`),
# the geometry is NOMINAL (what the control software knows), and `twin:` holds the physics
# (as-built truth, robot errors, noise). Lengths m, angles deg; twin parameter units are in their
# names (see bsdf_instrument/docs/twin.md for every name and its meaning).
name: csl-twin-config1
instruments:                         # faults: the fault policy (docs/reliability.md)
  tracker:    {driver: sim, address: "twin://tracker",
               faults: {beam_break_retries: 3, reconnect_attempts: 3,
                        reconnect_backoff_s: [1, 2, 4], call_timeout_s: 10}}
  robot:      {driver: sim, address: "twin://robot",
               faults: {protective_stop: pause, reconnect_attempts: 3,
                        reconnect_backoff_s: [1, 2, 4], call_timeout_s: 10}}
  stage:      {driver: sim, address: "twin://stage",
               faults: {reconnect_attempts: 3, reconnect_backoff_s: [1, 2, 4],
                        call_timeout_s: 10}}
  radiometer: {driver: sim, address: "twin://radiometer",
               faults: {overflow: range_up, reconnect_attempts: 3,
                        reconnect_backoff_s: [1, 2, 4], call_timeout_s: 10}}
geometry:
  s0_in_tracker: {rotvec_deg: [0, 0, 30], translation_m: [3.0, -1.5, 0.2]}   # approximate
  s1_in_s0:      {rotvec_deg: [0, 0, -90], translation_m: [0.0, 1.0, -0.8]}  # robot base
  tool:          {rotvec_deg: [0, 0, 0], translation_m: [0.0, 0.0, 0.2]}     # S3 in S2
  # S2 in S1 at home: the sample faces the source tilted 45 deg up, so its holder (0.2 m behind
  # it) points below the detector arm's plane and the characterisation may turn the arm to
  # 170 deg (an upright holder lies under the arm from beta ~ 150 deg: docs/reliability.md)
  home:          {rotvec_deg: [45, 0, 0], translation_m: [1.0, 0.141421, 0.658579]}
  smrs:
    S0: {S0-1: [-0.5, -0.5, -0.3], S0-2: [0.5, -0.5, -0.3], S0-3: [-0.5, 0.5, -0.3]}
    S1: {S1-1: [0.0, 0.0, 0.0], S1-2: [1.0, 0.0, 0.0], S1-3: [0.0, 1.0, 0.0]}
    S3: {S3-1: [-0.3, -0.3, 0.0], S3-2: [0.3, -0.3, 0.0], S3-3: [0.3, 0.3, 0.0], S3-4: [-0.3, 0.3, 0.0]}
  detector:
    smr: DET
    radius_m: 0.5
    centre_s0_m: [0.0, 0.0, 0.0]
    axis_s0: [0, 0, 1]
    characterisation_betas_deg: [10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 110, 120, 130, 140,
                                 150, 160, 170]
  incident_s0: [-1, 0, 0]
optics:
  pinhole_diameter_m: 2.0e-3
  focal_length_m: 0.5
  wavelength_m: 633.0e-9
  bandwidth_m: 1.0e-9
  spot_diameter_m: 0.05
  # the source's stated stability (a HeNe's datasheet order; the twin's source drifts so)
  source_drift_rel_per_h: 1.0e-4
# The arm (docs/twin.md "The arm"): a UR10e on a pedestal whose SMRs define S1; its base sits
# at (0.8, -0.3, 0.2) m in S1, upright, the placement that keeps every pose of the shipped
# sequences on one IK branch far from the three singularities (|sin q5| >= 0.84,
# |sin q3| >= 0.76, wrist point 0.23 m from the shoulder cylinder). Payload: sample + holder.
arm:
  model: UR10e
  base_in_s1: {rotvec_deg: [0, 0, 0], translation_m: [0.8, -0.3, 0.2]}
  payload_kg: 3.0
  payload_cog_m: [0.0, 0.0, 0.08]
  # joints near home (they give the IK branch, shoulder 0 wrist 0 elbow 1, and the turns)
  home_joints_deg: [87.2, -103.35, -110.21, 168.53, 88.02, 1.98]
# Safety limits (bsdf_instrument/docs/safety.md; the choice is explained in docs/reliability.md).
limits:
  workspace:                 # the twin robot's assumed reach, flange origin in S1 (m)
    box_s1_m: {min: [0.5, -0.4, 0.3], max: [1.5, 0.6, 1.5]}
    sphere_s1_m: {centre: [0, 0, 0], radius: 1.75}
  sample:                    # the diffuser disc (its SMR frame is out of the arm's plane)
    shape: disc
    diameter_m: 0.1
    box_s0_m: {min: [-0.3, -0.3, -0.3], max: [0.3, 0.3, 0.9]}
    floor_z_s0_m: -0.3       # the table top under the sample
  speed: {max_tool_speed_m_s: 0.5, max_tool_acceleration_m_s2: 1.5}
  correction:                # measured on the twin (8 seeds x 60 fields): <= 1429 arcsec, 4.7 mm
    max_rotation_arcsec: 3600
    max_translation_m: 0.01
  stage: {beta_min_deg: -175, beta_max_deg: 175}
  keep_out:                  # the detector arm in the sample's plane, from 0.1 m to 0.8 m
    arm_inner_radius_m: 0.1
    arm_outer_radius_m: 0.8
    clearance_m: 0.03
    tool_radius_m: 0.02      # the sample holder, 0.2 m behind the sample
    flange_radius_m: 0.06    # flange and wrist
  joints:                    # joint space (docs/safety.md "Joint space"): on the twin's UR10e
    singularity: {wrist_min_sin: 0.1, elbow_min_sin: 0.1, shoulder_min_m: 0.05}
    max_joint_move_deg: 200  # a straight move that turns a joint more is refused
    limit_margin_deg: 5      # from the ±360° (elbow ±180°) limits; past it: an unwinding movej
    path_samples: 8
twin:
  seed: 1
  tracker: {sigma_m: 10.0e-6, tof_sigma_m: 20.0e-6, beam_break_prob: 0.0, measure_time_s: 1.5}
  robot:
    error_model: auto                # the arm (arm: above); 'field': the old sinusoid field
    # the one size: per-unit DH offsets scaled so a theoretical alignment errs by this (RMS of
    # the components over the workspace, arm and as-built tool): Table 2 "before" ~390"
    systematic_rot_arcsec: 383.9
    arm_length_sigma_m: 2.0e-4       # per-unit DH offsets, kinematics.md §6 sizes
    arm_twist_sigma_arcsec: 130.0
    arm_parallel_twist_sigma_arcsec: 600.0
    arm_zero_sigma_arcsec: 10.0
    joint_deflection_arcsec: 120.0   # at each joint's maximum torque (assumed; docs/twin.md)
    joint_speed_deg_s: 60.0          # URScript movej defaults (UR publishes no accelerations)
    joint_accel_deg_s2: 80.0
    systematic_pos_m: 300.0e-6       # field model only
    systematic_terms: 8
    systematic_wavenumber: 1.5
    systematic_wavenumber_per_m: 2.0
    repeat_rot_arcsec: 7.7           # from Table 2's config 1 after-value; docs/twin.md
    repeat_pos_m: 13.8e-6            # ISO 9283 RP +-0.05 mm (UR10e) = 3.62 sigma
    angular_speed_deg_s: 20.0        # Cartesian speeds: the field model's move times
    linear_speed_m_s: 0.25
    settle_s: 1.0
    park_translation_m: [0.0, 0.0, 0.6]
  frames: {s0_rot_arcsec: 600.0, s0_pos_m: 5.0e-3, s1_rot_arcsec: 120.0, s1_pos_m: 1.0e-3,
           tool_rot_arcsec: 60.0, tool_pos_m: 5.0e-4, smr_layout_sigma_m: 0.0}
  detector: {axis_tilt_arcsec: 30.0, wobble_arcsec: 5.0, wobble_phase_deg: 30.0,
             centre_offset_m: 1.0e-4, beta_offset_arcsec: 20.0, distance_m: 0.8,
             acceptance_deg: 0.5, speed_deg_s: 10.0, settle_s: 0.2}
  theodolite: {sigma_arcsec: 3.0, distance_m: 2.0, mirror_distance_m: 2.0}
  source: {signal_a: 1.0e-4, noise_rel: 1.0e-5, drift_rel_per_h: 1.0e-4, incident_tilt_arcsec: 20.0}
  sample: {smr_spacing_m: 0.6, smr_layout: square, model: lambertian, reflectance: 0.98}
  radiometer: {noise_floor_a: 2.0e-14, noise_of_range_rel: 2.0e-6, dark_a: 5.0e-13,
               offset_a: 2.0e-12, line_frequency_hz: 50.0}
