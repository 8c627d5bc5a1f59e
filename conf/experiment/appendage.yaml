# Appendage (docs/physics.md §6.4): appendage cells on a floor row, midline-peaked cable, 12 noisy replicas.
defaults:
  - appendage_schema
  - _self_

# merge-then-resolve-by-force (docs/physics.md §3.7; why: experiments/appendage_resolve/README.md:
# 6 T1s per replica against 792-861, floor cell still extruded, the kinks of E(t), height 1.00);
# experiment.junctions=paper for the paper's rule (the committed tables of experiments/appendage).
# The Python appendage.Config() keeps paper, as budding.Config() does.
junctions: resolve
