# Ray (optional extra: `pip install -e ".[ray]"`) on a running cluster: start it first with
# `ray get-auth-token --generate` (Ray >= 2.61 refuses `ray start --head` without a token)
# and `ray start --head`, then every job connects with address: auto.
defaults:
  - ray

ray:
  init:
    address: auto
    # hydra-ray-launcher 1.2.2 sets object_store_memory when the key is absent, and Ray refuses
    # it when connecting to a running cluster; null keeps the key and passes nothing
    object_store_memory: null
  remote:
    num_cpus: 1
