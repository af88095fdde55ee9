"""Shared fixtures of the flow tests: one Prefect test server per session, small configs."""

import pytest

from flows.config import compose

# A scene small enough for CI: 16 frames at 160x120; the tracker runs at full (160x120) size.
SMALL = [
    "dataset.num_frames=16",
    "dataset.width=160",
    "dataset.height=120",
    "tracker.icp.finest_downsample=0",  # track the 160x120 frames at full size
    "runner.progress=false",
    "scoring.gt_density_per_m2=400",
    "scoring.visibility_frame_stride=4",
    "network.checkpoint=null",  # the network's steps have their own tests (test_network_flow.py)
]


@pytest.fixture(scope="session")
def prefect_server():
    """One ephemeral Prefect API for the whole session (each start costs 7-15 s on 2 cores)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=90):
        yield


@pytest.fixture
def small_cfg(tmp_path):
    def make(*overrides):
        # A group switched by the test (dataset=redwood, tracker=groundtruth) drops its small settings.
        switched = {o.split("=")[0] for o in overrides if "=" in o and "." not in o.split("=")[0]}
        base = [b for b in SMALL if b.split(".")[0] not in switched]
        return compose([*base, f"paths.store={tmp_path / 'store'}", f"paths.outputs={tmp_path / 'outputs'}", *overrides])

    return make
