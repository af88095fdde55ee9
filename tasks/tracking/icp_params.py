"""Settings of the ICP tracker (``tasks.tracking.icp_tracker``): ``ICPParams``, one field per knob,
each with the measurement that set its default. ``conf/tracker/icp.yaml`` sets any of them."""

from __future__ import annotations

from dataclasses import dataclass

from tasks.tracking.loop_closure import LoopClosureParams
from tasks.tracking.relocalisation import RelocalisationParams


@dataclass(frozen=True)
class ICPParams:
    """Settings of ``track_icp``; sequences are per pyramid level, coarse to fine."""

    pyramid_levels: int = 4  # ICP levels (finest first built, each half the size of the one above)
    # 2x2 halvings from the input to the finest level (1: 640x480 -> 320x240); -1 (the default): as
    # many as bring the width to finest_width or below (640x480 -> 320x240, 320x240 stays).
    finest_downsample: int = -1
    finest_width: int = 320
    # Keyframe refinement (default since v5): ordinary frames are registered down to the level
    # above the finest only (40x30 -> 160x120 for 640x480 input); a frame that becomes a keyframe is
    # then refined at the finest level (320x240; the last of iterations / max_dist_m /
    # source_stride) against the frame it was registered to, so the keyframe chain, where drift
    # accumulates, has the finest level's accuracy. benchmarks/tracking.py: 300-frame rooms 3.9-4.7
    # vs 6.5-8.2 ms of CPU per frame at the same ATE (0.28 / 0.31 / 0.74 vs 0.30 / 0.32 / 0.73 mm);
    # 1000 frames 0.93 / 0.72 mm (default / fast room) vs 0.92 / 0.76 for 320x240 on every frame,
    # and 1.99 / 1.24 for a plain 160x120 finest level (finest_downsample -1, pyramid_levels 3).
    # The 80x60 level needs its 10 steps here: with 6 the coarse pose ends in a basin the 320x240
    # refinement does not leave (1000 frames: 2.04 mm). False: every frame down to the finest level.
    refine_keyframes: bool = True
    # Frames whose constant-velocity prediction comes from a measured velocity (the previous two
    # frames tracked) start one level finer (80x60 for 640x480 input): their result must land
    # within max_deviation_m / _deg (3 cm, 3 deg) of the prediction or it fails the check, and the
    # next level's gate (max_dist_m[1], 5 cm) already covers that, so the coarsest level's wider
    # basin only adds ways to slide. benchmarks/tracking.py, 1000 frames: oblique room 0.84 mm and
    # no frame lost (1.07 mm, frame 750 lost with the coarsest level), default / fast 0.91 / 0.72
    # mm (0.93 / 0.72); and ~0.1 ms less per frame. Used only with at least two levels to register.
    skip_coarsest_level: bool = True
    iterations: tuple[int, ...] = (10, 10, 6, 4)  # Gauss-Newton steps per level, coarse to fine (upper bound)
    max_dist_m: tuple[float, ...] = (0.10, 0.05, 0.025, 0.025)  # point-to-plane gate per level, metres
    source_stride: tuple[int, ...] = (1, 1, 1, 1)  # use every n-th source row and column per level
    min_normal_cos: float = 0.8  # pairs whose normals differ by more than acos(0.8) = 37 deg are rejected
    huber_m: float = 0.01  # Huber threshold of the point-to-plane residual, metres
    depth_weight_power: float = 2.0  # weight (1/z)^p: depth noise grows with distance
    depth_min_m: float = 0.1  # nearer depth is ignored
    depth_max_m: float = 5.0  # farther depth is ignored
    edge_rel_diff: float = 0.05  # a depth step above this fraction of z is an edge (no normal, no averaging)
    photometric_weight: float = 0.0  # weight of the intensity term, ~(sigma_depth / sigma_intensity)^2 (0 = depth only)
    photometric_huber: float = 0.1  # Huber threshold of intensity residuals (intensity in [0, 1])
    photometric_min_gradient: float = 0.01  # skip pixels whose reference gradient is below (per pixel)
    photometric_max_depth_diff_m: float = 0.05  # occlusion gate of the intensity term
    convergence_eps: float = 2e-4  # stop a level when the update is below (metres and radians; 5e-5 until v4: same ATE, 1.5x the time)
    keyframe_translation_m: float = 0.20  # new keyframe after this much motion from the keyframe ...
    keyframe_rotation_deg: float = 20.0  # ... or this much rotation ...
    keyframe_min_overlap: float = 0.5  # ... or when fewer source pixels than this share land on the keyframe
    min_valid_depth_share: float = 0.05  # lost when fewer pixels than this have depth
    min_inlier_share: float = 0.3  # lost when fewer valid source pixels than this share match
    max_rms_m: float = 0.02  # lost when the finest level's point-to-plane RMS exceeds this
    min_conditioning: float = 1e-5  # lost when min/max eigenvalue of the (depth-scaled) Hessian is below
    max_jump_m: float = 0.25  # lost when the estimate is this far from the constant-velocity prediction ...
    max_jump_deg: float = 20.0  # ... or rotated this much from it
    # The same, tighter, once the velocity was measured between two tracked frames (300-frame
    # benchmark rooms: at most 1.2 cm / 0.9 deg; a velocity reversed within one frame: 2.2 cm / 1.5 deg)
    max_deviation_m: float = 0.03
    max_deviation_deg: float = 3.0
    # Lost when more of the source (level 1) than this lands in front of the reference surface ...
    # (benchmark rooms: at most 0.5%; a frame slid along the sphere of tests/scenes.py: 10.7%)
    max_free_space_share: float = 0.04
    free_space_margin_m: float = 0.03  # ... by more than this (or free_space_margin_rel of the depth, the larger)
    free_space_margin_rel: float = 0.03
    manhattan_weight: float = 0.0  # Manhattan rotation prior, relative to ICP's rotation information (0 = off)
    manhattan_angle_deg: float = 10.0  # normals within this angle of a Manhattan axis belong to it
    plane_weight: float = 0.0  # plane-to-plane (same / parallel / perpendicular) term vs ICP's information (0 = off)
    plane_angle_deg: float = 10.0  # planes within this angle are parallel (or perpendicular within it)
    plane_offset_m: float = 0.05  # parallel planes whose offsets agree this well are the same plane
    # numba threads per kernel (0: all cores). The kernels scale to 2 cores on an idle machine
    # (~1.8x), but on a shared machine a fork-join kernel waits for its slowest thread and ran 5-20x
    # slower than single-threaded; one thread also leaves the other core to mapping (the paper runs
    # tracking and mapping side by side). numba's workqueue threading layer does not allow parallel
    # kernels to be launched from two Python threads at once.
    num_threads: int = 1
    relocalisation: RelocalisationParams = RelocalisationParams()  # lost frames (a mapping in configs)
    loop_closure: LoopClosureParams = LoopClosureParams()  # pose graph over keyframes (a mapping in configs)

    def __post_init__(self) -> None:
        # Configs give the nested settings as mappings.
        for name, cls in (("relocalisation", RelocalisationParams), ("loop_closure", LoopClosureParams)):
            value = getattr(self, name)
            if isinstance(value, dict):
                object.__setattr__(self, name, cls(**value))
            elif isinstance(value, bool):  # `loop_closure: true` is short for enabled
                object.__setattr__(self, name, cls(enabled=value))
        n = self.pyramid_levels
        if n < 1 or self.finest_downsample < -1 or self.finest_width < 1:
            raise ValueError("pyramid_levels must be >= 1, finest_downsample >= -1 (-1: auto) and finest_width >= 1")
        if self.refine_keyframes and n < 2:
            raise ValueError("refine_keyframes needs pyramid_levels >= 2 (the finest level is the refinement's)")
        for name in ("iterations", "max_dist_m", "source_stride"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"ICPParams.{name} needs one value per pyramid level ({n}), got {getattr(self, name)}")
        if any(s < 1 for s in self.source_stride):
            raise ValueError("source_stride values must be >= 1")

    def finest_halvings(self, width: int) -> int:
        """2x2 halvings from an input ``width`` pixels wide to the finest level: ``finest_downsample``,
        or with -1 (auto) as many as bring the width to ``finest_width`` or below."""
        if self.finest_downsample >= 0:
            return self.finest_downsample
        halvings, w = 0, width
        while w > self.finest_width and w // 2 >= 8:
            w, halvings = w // 2, halvings + 1
        return halvings
