# semrecon score: score an external trajectory and/or mesh against a dataset's ground truth.
#   semrecon score dataset=tum dataset.root=... trajectory=/path/estimate.txt
#   semrecon score mesh=/path/mesh.ply            (mesh assumed in the ground-truth frame unless
#                                                  a trajectory is given to align it)
#   semrecon score labels=/run/labels.txt mesh=/run/semantic_mesh.ply trajectory=/run/trajectory.txt
#                                                 (per-vertex NYU40 labels, ScanNet rules, per_class.csv)
defaults:
  - dataset: synthetic
  - scoring: default
  - fusion: default     # fusion.transfer_distance_m: the labels step's label transfer distance
  - paths: default
  - runner: local
  - _self_

scoring:
  visibility_max_depth: null  # an external mesh: its fusion depth range is not known

trajectory: null   # TUM text, Redwood .log or ScanNet pose/ folder
mesh: null         # PLY / OBJ in world coordinates
labels: null       # ScanNet benchmark .txt: one NYU40 id per vertex of `mesh`
gt_mesh: null      # PLY / OBJ ground truth for `mesh` (any dataset; default: the dataset's own)

hydra:
  job:
    chdir: false
  job_logging:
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
    dir: ${paths.outputs}/score/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
