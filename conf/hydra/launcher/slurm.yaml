# SLURM through submitit: `python -m torchvertex -m hydra/launcher=slurm ...`.
# Each job asks for cpus_per_task cores; the job sets torch's threads to the same number.
defaults:
  - submitit_slurm

cpus_per_task: 4
mem_gb: 8
timeout_min: 120
partition: null
array_parallelism: 64
