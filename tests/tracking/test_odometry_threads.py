"""tracker=rgbd_odometry runs Open3D's OpenMP kernels on tracker.odometry.num_threads threads, and
leaves the caller's setting as it found it (issue 13, item 9)."""

import ctypes

import numpy as np
import pytest

from tasks.synthetic import SyntheticConfig, open_synthetic_sequence
from tasks.tracking.poses import OdometryParams, openmp_threads, track_rgbd_odometry

import open3d  # noqa: F401  (loads the libgomp Open3D runs on)

GOMP = ctypes.CDLL("libgomp.so.1")


def _threads_seen_while_tracking(num_threads: int) -> list[int]:
    seq = open_synthetic_sequence(SyntheticConfig(seed=3, num_frames=3, width=160, height=120))
    frames = ((True, f.color, f.depth) for f in seq)
    seen = []  # on_frame runs in the tracking thread, between Open3D calls
    track_rgbd_odometry(frames, 3, seq.depth_camera, OdometryParams(num_threads=num_threads),
                        on_frame=lambda *a: seen.append(GOMP.omp_get_max_threads()))  # fmt: skip
    return seen


@pytest.mark.parametrize("num_threads", [1, 2, 0])
def test_odometry_uses_the_configured_openmp_threads_and_restores_them(num_threads):
    GOMP.omp_set_num_threads(3)  # the caller's own setting
    try:
        seen = _threads_seen_while_tracking(num_threads)
        assert seen == [num_threads or GOMP.omp_get_num_procs()] * 3
        assert GOMP.omp_get_max_threads() == 3
    finally:
        GOMP.omp_set_num_threads(GOMP.omp_get_num_procs())


def test_a_negative_thread_count_names_the_option():
    with pytest.raises(ValueError, match="tracker.odometry.num_threads"):
        with openmp_threads(-1):
            pass


def test_the_tracker_config_sets_one_thread_by_default():
    from flows.config import compose

    cfg = compose(["tracker=rgbd_odometry"])
    assert cfg.tracker.odometry.num_threads == 1 == OdometryParams().num_threads
