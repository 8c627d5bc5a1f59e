# Cable buckling (docs/physics.md §6.1): scan the cable tension T; h and lambda_m for the four cases.
defaults:
  - cable_buckling_schema
  - _self_
