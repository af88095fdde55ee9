# semrecon run: one scene through frames -> poses -> tsdf -> score.
# Every value can be overridden on the command line, e.g. `semrecon run tsdf.voxel_size=0.04`.
defaults:
  - dataset: synthetic
  - tracker: icp
  - keyframes: motion
  - tsdf: default
  - segmenter: simulated
  - masks: default
  - fusion: default
  - network: default
  - scoring: default
  - paths: default
  - runner: local
  - experiment: null
  - _self_
  - override hydra/help: semrecon

hydra:
  job:
    chdir: false
  job_logging:  # quiet: semrecon's step lines at INFO, everything else (Prefect, httpx) WARNING
    formatters:
      simple:
        format: "[%(asctime)s] %(message)s"
    root:
      level: WARNING
    loggers:
      semrecon:
        level: INFO
      prefect:
        level: WARNING
      httpx:
        level: WARNING
  run:
    dir: ${paths.outputs}/runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  sweep:
    dir: ${paths.outputs}/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
    subdir: ${hydra:job.num}
  callbacks:  # a multirun's members in one table + plots (sweep_results.csv, plots/, report.html)
    sweep_results:
      _target_: flows.sweep_results.SweepResults
