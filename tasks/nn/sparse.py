"""Public API of the sparse-convolution backend (pure PyTorch; CPU and CUDA alike).

    from tasks.nn.sparse import SparseTensor, voxelize, SubMConv3d, SparseConv3d, ...

Conventions (detail in the modules named):
* coordinates: int64 (N, 4) ``(batch, x, y, z)`` in finest-voxel units, batch in [0, 4095],
  x, y, z in [-65536, 65535]; int64 key encoding; neighbour search by a dense grid of rows
  where the bounding box is small, by sort + searchsorted elsewhere (``tasks.nn.kernel_map``);
* ``SparseTensor`` and its shared ``CoordinateManager``, which builds each coordinate set and
  kernel map once per (stride, kernel size, dilation) (``tasks.nn.sparse_tensor``);
* layers and weight layout ``(K**3, C_in, C_out)``, offset index ``ix + K*iy + K*K*iz``, the same
  as MinkowskiEngine's (``tasks.nn.sparse_layers``).
"""

from tasks.nn.kernel_map import (BATCH_MAX, COORD_MAX, COORD_MIN, KernelMap, decode_keys,
                                 encode_keys, kernel_offsets)
from tasks.nn.sparse_layers import (FeatureWise, SparseBatchNorm, SparseConv3d,
                                    SparseConvTranspose3d, SparseDropout, SparseMaxPool3d,
                                    SparseReLU, SubMConv3d, conv3d_weight_to_kernel,
                                    convert_minkowski_kernel, convert_minkowski_state_dict,
                                    coordinate_max_pool, global_max_pool,
                                    kernel_to_conv3d_weight, kernel_to_conv_transpose3d_weight,
                                    max_pool_onto, segment_max, sparse_conv)
from tasks.nn.sparse_tensor import (CoordinateManager, SparseTensor, Voxelization, sparse_cat,
                                    voxelize)

__all__ = [
    "BATCH_MAX", "COORD_MAX", "COORD_MIN", "KernelMap", "decode_keys", "encode_keys",
    "kernel_offsets", "FeatureWise", "SparseBatchNorm", "SparseConv3d", "SparseConvTranspose3d",
    "SparseDropout", "SparseMaxPool3d", "SparseReLU", "SubMConv3d", "conv3d_weight_to_kernel",
    "convert_minkowski_kernel", "convert_minkowski_state_dict", "coordinate_max_pool",
    "global_max_pool", "kernel_to_conv3d_weight", "kernel_to_conv_transpose3d_weight",
    "max_pool_onto", "segment_max", "sparse_conv", "CoordinateManager", "SparseTensor",
    "Voxelization", "sparse_cat", "voxelize",
]
