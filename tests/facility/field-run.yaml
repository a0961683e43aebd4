# A small twin run for the BSDF field plan's test: characterise, calibrate three fields, acquire
# a calibrated field and one between calibrated ones.
name: facility-field
sample:
  id: LAMBERTIAN-FACILITY
  orientation_mark: "notch at +X of S3"
operator: test
phases:
  - characterise:
      smr_samples: 1
  - calibrate:
      fields:
        - [0, 0, 30, 180]
        - [30, 0, 30, 180]
        - [45, 0, 45, 180]
      tolerance_arcsec: 35
      max_iterations: 3
  - acquire:
      fields:
        - [30, 0, 30, 180]
        - [20, 0, 40, 180]
      samples: 10
      calibration: this
      compensation: nearest
      reference: {samples: 20}
      dark: {samples: 20}
