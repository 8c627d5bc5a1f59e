experiment:
  name: intercalation
  nx: 16
  ny: 19
  high: 3.0
  ramp_c: 1.0
  ramp_d: 10.0
  dt: 0.001
  t_max: 10.5
  force_tol: 1.0e-06
  record_every: 10
  threshold: null
  seed: 0
threads: 0
progress: null
