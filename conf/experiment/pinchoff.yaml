# The pinch-off phase diagram T_crit(c, f) (docs/physics.md, the budding study): the
# committed diagram of experiments/pinchoff_phase_diagram/ as one queued, compiled,
# resumable job. `python -m torchvertex experiment=pinchoff` runs it into outputs/pinchoff/;
# the same command again continues it (finished runs are skipped, running ones continue
# from their last checkpoint); `python -m torchvertex.sweep outputs/pinchoff` tabulates
# T_crit. The 20 x 23 sheet with its 34-cell patch, 3D only, the reference step of docs/physics.md §8 (dt <= 0.01,
# max_step 0.02), window t <= 120: 5 cable tensions per f x 5 bending stiffnesses x 4 seeds
# = 400 grid runs, then the 22 refinement points (88 runs) inside each (f, c)'s closure
# bracket. A subset: experiment.points=null experiment.f=0.5 experiment.c=[0,0.1]
# experiment.T=[4.5,5.5]; adaptive refinement instead of the committed points:
# experiment.refine.enabled=true (with the grid alone in experiment.points).
defaults:
  - budding_schema
  - _self_

run_dir: outputs/pinchoff
n_seeds: 4
compare_2d: false
checkpoint_every: 1000
points:
  # the grid: per f, the 5 cable tensions that bracket the onset of ring closure
  - {f: 1.0, c: [0.0, 0.05, 0.1, 0.15, 0.2], T: [5.0, 6.0, 7.0, 8.5, 10.0]}
  - {f: 0.5, c: [0.0, 0.05, 0.1, 0.15, 0.2], T: [3.5, 4.5, 5.5, 6.5, 7.5]}
  - {f: 0.2, c: [0.0, 0.05, 0.1, 0.15, 0.2], T: [2.5, 3.5, 4.5, 5.5, 6.5]}
  - {f: 0.1, c: [0.0, 0.05, 0.1, 0.15, 0.2], T: [2.0, 3.0, 4.0, 5.0, 6.0]}
  # the refinement: one (two at f = 0.5, c >= 0.15) cable tension inside each closure bracket
  - {f: 1.0, c: 0.0, T: 6.5}
  - {f: 1.0, c: [0.05, 0.1, 0.15, 0.2], T: 7.75}
  - {f: 0.5, c: [0.0, 0.05], T: 4.0}
  - {f: 0.5, c: 0.1, T: 5.0}
  - {f: 0.5, c: [0.15, 0.2], T: [5.0, 6.0]}
  - {f: 0.2, c: [0.0, 0.05, 0.1], T: 3.0}
  - {f: 0.2, c: [0.15, 0.2], T: 4.0}
  - {f: 0.1, c: [0.0, 0.05, 0.1], T: 2.5}
  - {f: 0.1, c: [0.15, 0.2], T: 3.5}
tissue:
  nx: 20
  ny: 23
  patch_radius: 3.1
  z_noise: 0.1
  max_sides: 16
topology:
  policy: stochastic
  min_threshold: 0.05
  t2_area: 0.05
dynamics:
  dt_max: 0.01
  max_step: 0.02
  t_max: 120.0
  max_steps: 40000
  check_every: 50
  record_every: 50
