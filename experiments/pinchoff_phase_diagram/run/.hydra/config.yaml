experiment:
  name: budding
  T:
  - 3.0
  - 4.5
  - 6.0
  n_seeds: 4
  seed: 0
  c: 0.0
  f: 0.5
  noise: 0.15
  points:
  - f: 1.0
    c:
    - 0.0
    - 0.05
    - 0.1
    - 0.15
    - 0.2
    T:
    - 5.0
    - 6.0
    - 7.0
    - 8.5
    - 10.0
  - f: 0.5
    c:
    - 0.0
    - 0.05
    - 0.1
    - 0.15
    - 0.2
    T:
    - 3.5
    - 4.5
    - 5.5
    - 6.5
    - 7.5
  - f: 0.2
    c:
    - 0.0
    - 0.05
    - 0.1
    - 0.15
    - 0.2
    T:
    - 2.5
    - 3.5
    - 4.5
    - 5.5
    - 6.5
  - f: 0.1
    c:
    - 0.0
    - 0.05
    - 0.1
    - 0.15
    - 0.2
    T:
    - 2.0
    - 3.0
    - 4.0
    - 5.0
    - 6.0
  - f: 1.0
    c: 0.0
    T: 6.5
  - f: 1.0
    c:
    - 0.05
    - 0.1
    - 0.15
    - 0.2
    T: 7.75
  - f: 0.5
    c:
    - 0.0
    - 0.05
    T: 4.0
  - f: 0.5
    c: 0.1
    T: 5.0
  - f: 0.5
    c:
    - 0.15
    - 0.2
    T:
    - 5.0
    - 6.0
  - f: 0.2
    c:
    - 0.0
    - 0.05
    - 0.1
    T: 3.0
  - f: 0.2
    c:
    - 0.15
    - 0.2
    T: 4.0
  - f: 0.1
    c:
    - 0.0
    - 0.05
    - 0.1
    T: 2.5
  - f: 0.1
    c:
    - 0.15
    - 0.2
    T: 3.5
  shard: 0
  shards: 1
  batch_size: null
  workers: null
  checkpoint_every: 1000
  resume: true
  run_dir: outputs/pinchoff
  refine:
    enabled: false
    outcomes:
    - pinched
    - closed_flat
    - collapsed
    width: 0.5
    rounds: 3
    max_runs: 200
    digits: 2
  compare_2d: false
  tissue:
    nx: 20
    ny: 23
    patch_radius: 3.1
    z_noise: 0.1
    stretch: 1.0
    max_sides: 16
  dynamics:
    integrator: euler
    mobility: 1.0
    dt0: null
    dt_min: 1.0e-07
    dt_max: 0.01
    max_step: 0.02
    stability: 1.0
    atol: 0.0001
    t_max: 120.0
    force_tol: 0.001
    min_area: 0.0001
    area_outcome: failed
    max_steps: 40000
    min_progress: null
    progress_window: 200
    record_every: 50
    check_every: 50
    compile: null
    chunk_size: null
    dynamic_widths: null
  topology:
    policy: stochastic
    threshold: null
    threshold_factor: 2.0
    min_threshold: 0.05
    new_length_factor: 2.2
    window_steps: 20.0
    flip_probability: 0.5
    max_angle: 30.0
    length_spread: 1.0
    merge_after: null
    max_events: 8
    t2_area: 0.05
    energy_rule: false
    pinch:
      enabled: true
      neck_fraction: 0.1
      min_ring_edges: 2
      bud_aspect: 2.0
      one_side: 0.25
      collapse_fraction: 0.1
      flat_height: 0.05
      every: 10
    compile: null
  device: cpu
  dtype: float64
  save_geometry: true
  compact_every: 200
  trajectory_every: 0
threads: 0
progress: null
aggregate:
  by:
  - c
  - f
  where:
    dim: 3
  onsets:
    tcrit:
      parameter: T
      outcomes:
      - pinched
      title: 'budding: onset of pinch-off'
    tcrit_closure:
      parameter: T
      outcomes:
      - pinched
      - closed_flat
      - collapsed
      title: onset of ring closure (pinched, closed flat or collapsed)
