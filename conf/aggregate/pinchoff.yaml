# What `python -m torchvertex.sweep` computes for the pinch-off phase diagram (one batched
# job, or a multirun of its shards): T_crit of pinch-off and of ring closure per (c, f).
by: [c, f]
where:
  dim: 3
onsets:
  tcrit:
    parameter: T
    outcomes: [pinched]
    title: "budding: onset of pinch-off"
  tcrit_closure:
    parameter: T
    outcomes: [pinched, closed_flat, collapsed]
    title: onset of ring closure (pinched, closed flat or collapsed)
