# Growth-driven folding (docs/physics.md §6.6, §9; torchvertex/studies/growth.py): a patch of
# 14 proliferating cells (A0 growing at rate g, dividing on a gamma cycle clock of mean ln2/g,
# Hertwig's long-axis rule) in a non-growing 10 x 11 hexagonal sheet with a fixed boundary,
# in 3D and 2D-confined twins, batched over g x c x seeds in one queued job. This is the
# committed run of experiments/growth_folding/ (README there: sizes and time on this machine).
# A quick look: experiment.g=[0,0.1] experiment.c=0 experiment.n_seeds=1 experiment.dynamics.t_max=12
defaults:
  - growth_schema
  - _self_

g: [0.0, 0.05, 0.1]
c: [0.0, 0.1, 0.3]
n_seeds: 4
trigger: clock
direction: long
onset_height: 0.5
capacity_factor: 1.0
trajectory_every: 100
movie_g: 0.1
dynamics:
  t_max: 22.0
