# Calibrate only: characterise the bench and build a compensation table on a spread of fields,
# for later runs to reuse (`calibration: <this run's folder>` in their acquire phase).
#   bsdf-bench run sequences/calibrate-only.yaml --out runs/cal-2026-12-12
name: calibrate-only
sample:
  id: CALIBRATION-SAMPLE
  orientation_mark: "notch at +X of S3"
  description: "the sample holder used for the acquisitions that will reuse this table"
operator: technician
phases:
  - characterise:
      smr_samples: 3                 # average 3 tracker shots per SMR
  - calibrate:
      grid:                          # 4 x 4 in-plane fields, α = θi + θs from 20 to 140 deg
        theta_i_deg: [0, 25, 50, 70]
        phi_i_deg: [0]
        theta_s_deg: [20, 40, 55, 70]
        phi_s_deg: [180]
      tolerance_arcsec: 35           # geodesic: ~1.6x the ~21" RMS a corrected move lands at
      max_iterations: 3
      smr_samples: 2
