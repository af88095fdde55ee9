"""TSDF fusion + marching cubes (tasks/mapping/tsdf_mesh.py)."""

import numpy as np
import pytest

from tasks.geometry.camera import PinholeCamera
from tasks.mapping.tsdf_mesh import TSDFParams, fuse_tsdf
from tests.scenes import box_room_scene, orbit_poses, render_depth

CAM = PinholeCamera(320, 240, 262.5, 262.5, 159.5, 119.5)


@pytest.fixture(scope="module")
def exact_frames():
    scene = box_room_scene()
    frames = [(T, np.full((240, 320, 3), 128, np.uint8), render_depth(scene, CAM, T)) for T in orbit_poses(12)]
    return scene, frames


def test_exact_depth_gives_a_surface_within_a_fraction_of_a_voxel(exact_frames):
    # Catches half-pixel and half-voxel convention slips: without the +0.5 pixel-centre
    # correction for VoxelBlockGrid the mean error doubles.
    import open3d as o3d

    scene, frames = exact_frames
    res = fuse_tsdf(frames, CAM, TSDFParams(voxel_size=0.02))
    dist = scene.compute_distance(o3d.core.Tensor(res.mesh.vertices)).numpy()
    assert res.num_integrated == 12
    assert len(res.mesh.vertices) > 1000 and len(res.mesh.faces) > 1000
    assert dist.mean() < 0.1 * 0.02, dist.mean()


def test_frames_without_a_pose_are_skipped(exact_frames):
    _, frames = exact_frames
    nan = np.full((4, 4), np.nan)
    res = fuse_tsdf([frames[0], (nan, None, None), frames[1]], CAM, TSDFParams(voxel_size=0.04))
    assert res.num_integrated == 2


def test_no_posed_frame_is_an_error():
    with pytest.raises(ValueError, match="no frame has a pose"):
        fuse_tsdf([(np.full((4, 4), np.nan), None, None)], CAM)


def test_mesh_colours_come_from_the_frames(exact_frames):
    _, frames = exact_frames
    red = [(T, np.broadcast_to(np.array([200, 10, 10], np.uint8), c.shape).copy(), d) for T, c, d in frames[:3]]
    res = fuse_tsdf(red, CAM, TSDFParams(voxel_size=0.04))
    assert np.abs(res.mesh.colors.astype(int) - [200, 10, 10]).max() <= 2


def test_depth_goes_to_open3d_as_rounded_millimetres_with_nan_and_negative_as_no_measurement():
    from tasks.mapping.tsdf_mesh import depth_to_mm

    d = np.array([[np.nan, -0.5, 0.0, 0.0004, 0.0005, 0.0015, 0.0025, 1.2344, 1.2346, 65.534, 70.0, np.inf]], np.float32)
    out = np.empty(d.shape, np.uint16)
    depth_to_mm(d, out)
    assert out.tolist() == [[0, 0, 0, 0, 0, 2, 2, 1234, 1235, 65534, 65535, 65535]]  # halves to even, as np.rint
    with pytest.raises(ValueError, match="depth image is 12x1, the camera 2x2"):
        depth_to_mm(d, np.empty((2, 2), np.uint16))
