# TSDF fusion (Open3D VoxelBlockGrid, CPU) + marching cubes (tasks/mapping/tsdf_mesh.py).
voxel_size: 0.02       # metres
trunc_voxels: 4.0      # truncation = trunc_voxels * voxel_size
depth_max: 4.0         # metres
block_resolution: 8
block_count: 2000      # initial hash-map size; the CPU map grows by itself
weight_threshold: 1.0  # marching cubes where a voxel was observed at least this often
