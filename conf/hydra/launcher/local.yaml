# submitit on this machine: every job a separate process, one core each.
defaults:
  - submitit_local

cpus_per_task: 1
timeout_min: 120
