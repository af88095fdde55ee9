"""The toy scene the network tests share, and a helper on it."""

from tasks.nn.sparse import SparseTensor
from tasks.nn.toy_scene import make_toy_scene

ROOM = ((0.0, 0.0, 0.0), (3.0, 2.5, 2.5))


def toy_scene():
    """Three 48x64 views of a small room at 10 cm voxels (seed 0)."""
    return make_toy_scene(voxel_size=0.1, num_views=3, image_hw=(48, 64), room=ROOM, seed=0)


def fresh(x: SparseTensor) -> SparseTensor:
    """The same voxels on a new coordinate manager."""
    return SparseTensor(x.feats.clone(), x.coords.clone())
