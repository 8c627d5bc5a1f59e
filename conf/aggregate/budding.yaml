# What `python -m torchvertex.sweep` (and the callback at the end of a multirun) computes for
# a budding sweep, beyond the gathered table and the job status (torchvertex.sweep.Aggregation).
# The outer point is the multirun's swept parameters (by: null), e.g. c and f.
by: null
where:
  dim: 3            # the fits and the outcome figure count the 3D tissues, not their 2D twins
onsets:
  tcrit:
    parameter: T
    outcomes: [pinched]
    title: "budding: onset of pinch-off"
  tcrit_closure:
    parameter: T
    outcomes: [pinched, closed_flat, collapsed]
    title: onset of ring closure (pinched, closed flat or collapsed)
pairs:
  column: dim
  first: 3
  second: 2
  match: [T, seed]
  values: [energy, outcome]
  suffixes: [_3d, _2d]
  file: energy_3d_vs_2d.csv
