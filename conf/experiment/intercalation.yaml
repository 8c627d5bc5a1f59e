# Single intercalation (docs/physics.md §6.3): cases A-D in one batch on a 16 x 19 sheet.
defaults:
  - intercalation_schema
  - _self_
