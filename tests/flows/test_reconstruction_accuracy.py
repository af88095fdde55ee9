"""Reconstruction accuracy on synthetic scenes with ground-truth poses at 2 cm voxels: below 0.3
voxel with exact depth (catches half-pixel / half-voxel slips) and below 1.5 voxel with noise."""

import pytest

from flows.reconstruct import reconstruct

SCENE = ["dataset.num_frames=24", "dataset.width=320", "dataset.height=240", "tracker=groundtruth", "tsdf.voxel_size=0.02"]


@pytest.mark.parametrize("noise, bound", [(False, 0.3), (True, 1.5)])
def test_accuracy_with_ground_truth_poses_is_a_fraction_of_the_voxel(small_cfg, tmp_path, noise, bound):
    m = reconstruct(small_cfg(*SCENE, f"dataset.noise={str(noise).lower()}"), str(tmp_path / "run")).metrics
    print(f"noise={noise}: accuracy {m['recon_accuracy_m'] * 100:.2f} cm, completeness "
          f"{m['recon_completeness_m'] * 100:.2f} cm, F {m['recon_fscore']:.3f}")  # fmt: skip
    assert m["recon_accuracy_m"] < bound * 0.02
    assert m["recon_fscore"] > 0.8
