# Stiffness buckling (docs/physics.md §6.2): scan the softening factor f of the outside cells.
defaults:
  - stiffness_buckling_schema
  - _self_
