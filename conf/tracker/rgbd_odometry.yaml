# Open3D tensor multi-scale hybrid RGB-D odometry, frame-to-keyframe (tasks/tracking/poses.py).
method: rgbd_odometry
odometry:
  scale: 0.5                 # track at half resolution (320x240 for 640x480 input)
  iterations: [20, 10, 5]    # coarse to fine; Open3D's default (10, 5, 3) under-converges
  depth_max: 4.0             # metres
  depth_outlier_trunc: 0.07  # metres
  method: hybrid             # hybrid | point_to_plane | intensity
  keyframe_translation_m: 0.10
  keyframe_rotation_deg: 10.0
  min_fitness: 0.3
  max_jump_m: 0.25
  reanchor_after: 3          # lost this many frames in a row: restart from the current frame
  num_threads: 1             # Open3D OpenMP threads while tracking (0: all cores; unset, all cores ran at 0.8 fps under load)
