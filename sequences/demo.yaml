# Demo sequence: the whole job on the twin in well under a minute.
# Characterise the bench, calibrate the robot on a few fields, then acquire a small in-plane scan
# of the Lambertian sample (φi = 0, φs = 180: the detector on the far side of the normal).
# Run it:  bsdf-bench run sequences/demo.yaml --out runs/demo
name: demo
sample:
  id: LAMBERTIAN-DEMO
  orientation_mark: "notch at +X of S3"
  description: "twin Lambertian diffuser, rho = 0.98"
operator: technician
phases:
  - characterise:
      smr_samples: 1                 # stage angles: the bench geometry's characterisation_betas
  - calibrate:
      fields:                        # [θi, φi, θs, φs] deg: a few fields spread over the scan
        - [0, 0, 30, 180]
        - [0, 0, 70, 180]
        - [30, 0, 30, 180]
        - [45, 0, 45, 180]
        - [70, 0, 10, 180]
        - [70, 0, 70, 180]
      tolerance_arcsec: 35           # geodesic, per try: a corrected move lands at ~21" RMS on
                                     # the twin (its non-repeatable error), so 20" was missed by
                                     # all 3 tries on ~12 % of fields; 35" on none of 240
      max_iterations: 3              # a third try when a move lands on the repeatability tail
  - acquire:
      grid:
        theta_i_deg: [0, 30, 45, 70]
        phi_i_deg: [0]
        theta_s_deg: [15, 30, 45, 70]
        phi_s_deg: [180]
      samples: 10                    # radiometer readings per point
      nplc: 1.0
      range_a: auto
      calibration: this              # the table the calibrate phase above makes
      compensation: nearest          # the paper's method: the nearest calibrated field
      reference: {samples: 20}
      dark: {samples: 20}
