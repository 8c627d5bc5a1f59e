# Budding (docs/physics.md §6.5): batched T grid x seeds at one (c, f); 3D and 2D-confined twins.
# The default job is a small ensemble on the tiny sheet (about a minute); the study's own
# defaults (tissue=budding) are the 20 x 23 sheet with a 34-cell patch of docs/physics.md §8.
# Sweep the outer point with multirun: -m experiment.c=0,0.1 experiment.f=1,0.5
defaults:
  - budding_schema
  - _self_

T: [1.0, 2.0, 4.5, 8.0]
n_seeds: 3
c: 0.0
f: 0.5
tissue:
  nx: 10
  ny: 11
  patch_radius: 2.1
  z_noise: 0.3
dynamics:
  t_max: 40.0
  max_step: 0.03
  dt_max: 0.03
topology:
  # merge-then-resolve-by-force (docs/physics.md §3.7; why: experiments/junction_policy/README.md,
  # "Defaults"); experiment.topology.junctions=paper for the paper's rule
  junctions: resolve
