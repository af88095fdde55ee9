# Depth-only coarse-to-fine point-to-plane ICP, frame-to-keyframe, numba kernels (tasks/tracking/icp_tracker.py).
# Every field of tasks.tracking.icp_params.ICPParams can be set here; the defaults are documented there.
method: icp
icp:
  pyramid_levels: 4          # 640x480 input: 320x240, 160x120, 80x60, 40x30
  finest_downsample: -1      # halve the input until at most finest_width wide (640x480: finest level 320x240)
  finest_width: 320          # (finest_downsample -1, finest_width 160, pyramid_levels 3: 160x120, 2x the drift over 1000 frames)
  refine_keyframes: true     # ordinary frames stop at 160x120; keyframes are refined at 320x240 (half the CPU, same ATE)
  skip_coarsest_level: true  # frames with a measured velocity start at 80x60 (their result must stay within 3 cm / 3 deg anyway)
  convergence_eps: 2.0e-4    # a level stops once the update is below (metres, radians)
  iterations: [10, 10, 6, 4] # coarse to fine (the last: the keyframe refinement at 320x240)
  max_dist_m: [0.10, 0.05, 0.025, 0.025]
  source_stride: [1, 1, 1, 1]
  huber_m: 0.01
  depth_max_m: 5.0
  keyframe_translation_m: 0.20
  keyframe_rotation_deg: 20.0
  keyframe_min_overlap: 0.5
  manhattan_weight: 0.0      # Manhattan rotation prior (0 = off)
  num_threads: 1
  relocalisation:              # lost frames: ORB + pycolmap RANSAC PnP against keyframes, then ICP (tasks/tracking/relocalisation.py)
    enabled: true
  loop_closure:                # keyframe pose graph, Open3D LM + line process (tasks/tracking/loop_closure.py); poses artifact holds the corrected poses
    enabled: false
