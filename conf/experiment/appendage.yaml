# Appendage (docs/physics.md §6.4): appendage cells on a floor row, midline-peaked cable, 12 noisy replicas.
defaults:
  - appendage_schema
  - _self_
