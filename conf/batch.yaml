# semrecon batch: `semrecon run` mapped over every scene of a split, a list file or synthetic seeds.
# Every group and option of `semrecon run` applies to every scene (e.g. tsdf.voxel_size=0.04).
#   semrecon batch dataset=scannet dataset.root=/data/scannet dataset.split=val batch.runner=dask
#   semrecon batch batch.seeds=[0,1,2]            (synthetic rooms)
defaults:
  - config
  - _self_

batch:
  name: null            # folder ${paths.outputs}/batch/<name>; null = <dataset>-<hash of the shared config>
  runner: threads       # sequential | threads | processes | dask
  workers: 2            # threads, processes or LocalCluster workers (one thread each)
  dask_address: null    # tcp://host:8786 of an existing Dask cluster; null = a LocalCluster of `workers`
  scene_subflow: true   # Prefect: each scene a `reconstruct_scene` flow run with a task run per step (the UI
                        # shows steps, their logs and failures); false = the scene task calls the steps
                        # directly (the UI shows one task per scene; less per-scene orchestration cost)
  scenes_file: null     # a text file, one scene name per line (# comments); else dataset.split
  seeds: null           # synthetic: the room seeds, e.g. [0,1,2]; null = 0 .. num_scenes-1
  num_scenes: 3         # synthetic, when seeds is null
  scene_overrides: {}   # per scene: {room0001: ["tracker.method=groundtruth"]} (dotted keys of this config)

hydra:
  run:  # Hydra's own logs per invocation; the batch table lives in the batch folder (fixed per config)
    dir: ${paths.outputs}/batch/logs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
