# torchvertex app: `python -m torchvertex` (the default runs a small budding ensemble).
# Groups tissue/dynamics/topology/device are overlays inside the experiment node
# (experiment.tissue, experiment.dynamics, ...): unset = the study's own defaults.
defaults:
  - app_schema
  - experiment: budding
  - tissue: null
  - dynamics: null
  - topology: null
  - device: null
  - optional aggregate: ${experiment}   # conf/aggregate/<experiment>.yaml: what a sweep's aggregation fits
  - _self_

threads: 0        # torch threads per job; 0 = from the launcher (cpus_per_task, cores / n_jobs)
progress: null    # progress bar; null = only on a terminal and not when CI is set

hydra:
  job:
    chdir: false
  # Hydra writes its record of the job (config.yaml, hydra.yaml, overrides.yaml) before the
  # job starts: into a staging directory of this start, which the app makes the run
  # directory's .hydra/ only once the job owns the directory (torchvertex.app.claimed), so
  # that a job refused there leaves the first job's .hydra/ as it was
  output_subdir: .hydra-new-${now:%Y%m%d%H%M%S%f}
  run:
    dir: ${tv_run_dir:outputs/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}}   # experiment.run_dir when set
  sweep:
    dir: multirun/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  callbacks:
    aggregate:
      _target_: torchvertex.sweep.AggregateCallback
