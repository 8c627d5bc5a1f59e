# Ray (optional extra: `pip install -e ".[ray]"`) started by the sweep itself on this machine
# (address: null, no cluster and no token needed); one CPU, and so one torch thread, per job.
defaults:
  - ray

ray:
  init:
    address: null
  remote:
    num_cpus: 1
