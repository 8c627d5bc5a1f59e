# Ray (optional extra: `pip install "torchvertex[ray]"`), on a running cluster
# (`ray start --head` first) or locally when address is null.
defaults:
  - ray

ray:
  init:
    address: auto
  remote:
    num_cpus: 1
