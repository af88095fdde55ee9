# @package _global_
# semrecon run -m +sweep=voxel_size
hydra:
  sweeper:
    params:
      tsdf.voxel_size: 0.02,0.04
