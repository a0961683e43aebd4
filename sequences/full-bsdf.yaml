# A realistic BSDF measurement: characterise, calibrate on a coarse grid, then acquire in-plane
# and out-of-plane scans on a fine grid with the nearest calibrated correction (the paper's
# method). 5 incidences x 4 scatter azimuths x 14 scatter angles = 280 fields; on the real bench
# that is several hours (robot moves dominate), on the twin a few seconds.
#   bsdf-bench run sequences/full-bsdf.yaml --bench my-bench.yaml --out runs/SPL-001
name: full-bsdf
sample:
  id: SPL-001
  orientation_mark: "notch at +X of S3"
  description: "diffuser under test"
operator: technician
phases:
  - characterise:
      smr_samples: 3
  - calibrate:
      grid:
        theta_i_deg: [0, 30, 50, 70]
        phi_i_deg: [0]
        theta_s_deg: [15, 40, 60, 75]
        phi_s_deg: [90, 135, 180]
      # geodesic, compared with each corrected try: on this grid (out-of-plane φs, θi up to 70)
      # a corrected move lands at ~20" geodesic RMS (the robot's non-repeatable error, 6 twin
      # seeds x 48 fields), so a 20" tolerance was missed by 3 tries on several fields of every
      # run; 35" (1.75x that RMS) is missed by all 3 tries on < 0.1 % of fields, and the kept
      # correction is as good (what it leaves is the repeatability, whatever the stop)
      tolerance_arcsec: 35
      max_iterations: 3
      smr_samples: 2
  - acquire:
      grid:
        theta_i_deg: [0, 20, 40, 60, 70]
        phi_i_deg: [0]
        theta_s_deg: {start: 15, stop: 80, step: 5}
        phi_s_deg: [90, 120, 150, 180]
      samples: 10
      nplc: 1.0
      range_a: auto
      calibration: this
      compensation: nearest
      reference: {samples: 20}
      dark: {samples: 20}
