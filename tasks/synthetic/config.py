"""Configuration of the synthetic RGB-D room generator (the embedded default dataset)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from tasks.geometry.camera import PinholeCamera

ROOM_TYPES = ("bedroom", "living", "office", "kitchen", "bathroom")
FOOTPRINTS = ("rect", "L", "oblique")


@dataclass(frozen=True)
class SyntheticConfig:
    """Everything that defines one synthetic sequence; same config, same bytes.

    Camera: ``fx, fy, cx, cy`` left None give the Kinect-like 525 / 319.5 / 239.5 of a 640x480
    image, scaled to ``width`` x ``height`` (pixel centres at integer coordinates).
    Room: ``room_type`` "auto" (seed % 5 picks it, so any 5 consecutive seeds hold all five
    types), "random" or one of ``ROOM_TYPES``; ``footprint`` "random" (rectangle,
    L-shape or oblique walls, p = 0.45 / 0.3 / 0.25) or one of ``FOOTPRINTS``; ``room_size_m``
    (width, depth) overrides the type's size range; ``rotate_room`` turns the whole room by a
    random yaw in the world frame; ``rotated_furniture`` is the probability that a free-standing
    object takes an arbitrary yaw instead of following the walls (1.0 with footprint "oblique"
    gives non-Manhattan rooms for tracking benchmarks).
    Camera path: speed along the path ``speed_mps``, at ``camera_height_m`` (min, max) metres,
    with ``closeup_fraction`` of the views 0.4-1 m from an object, a hand-held shake scaled by
    ``shake`` (0 = none), ``fast_motion`` segments ``fast_factor`` times faster.
    Sensor: ``noise`` False gives exact z-depth (range limits still apply); the Kinect-like model
    uses ``baseline_m`` and ``disparity_subpixel`` (see ``tasks.synthetic.render``).
    """

    seed: int = 0
    num_frames: int = 150  # conf/dataset/synthetic.yaml's, the demo's
    width: int = 640
    height: int = 480
    fx: Optional[float] = None
    fy: Optional[float] = None
    cx: Optional[float] = None
    cy: Optional[float] = None
    fps: float = 30.0
    noise: bool = True
    max_depth_m: float = 4.5
    min_depth_m: float = 0.3
    gt_max_edge_m: float = 0.05
    # room
    room_type: str = "auto"
    footprint: str = "random"
    room_size_m: Optional[tuple] = None
    room_height_m: tuple = (2.4, 3.0)
    rotate_room: bool = True
    rotated_furniture: float = 0.3
    min_objects: int = 8
    max_objects: int = 20
    # camera path
    speed_mps: float = 0.3
    max_angular_speed_dps: float = 60.0
    camera_height_m: tuple = (1.0, 1.8)
    closeup_fraction: float = 0.5
    shake: float = 1.0
    fast_motion: bool = False
    fast_factor: float = 3.0
    # sensor
    baseline_m: float = 0.075
    disparity_subpixel: int = 8
    color_noise_std: float = 2.0

    def __post_init__(self):
        if self.room_type not in ("auto", "random") and self.room_type not in ROOM_TYPES:
            raise ValueError(f"room_type {self.room_type!r}: expected 'auto', 'random' or one of {ROOM_TYPES}")
        if self.footprint != "random" and self.footprint not in FOOTPRINTS:
            raise ValueError(f"footprint {self.footprint!r}: expected 'random' or one of {FOOTPRINTS}")
        if self.num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {self.num_frames}")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise ValueError(f"need 0 < min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")
        if self.gt_max_edge_m <= 0.005:
            raise ValueError(f"gt_max_edge_m must be > 5 mm, got {self.gt_max_edge_m}")

    def camera(self) -> PinholeCamera:
        base = PinholeCamera(640, 480, 525.0, 525.0, 319.5, 239.5).scaled(self.width, self.height)
        return PinholeCamera(
            self.width, self.height,
            base.fx if self.fx is None else self.fx, base.fy if self.fy is None else self.fy,
            base.cx if self.cx is None else self.cx, base.cy if self.cy is None else self.cy,
        )  # fmt: skip
