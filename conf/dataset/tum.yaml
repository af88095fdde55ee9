# Read from the official tum layout under dataset.root (tasks/io/tum reader).
name: tum
root: ???
scene: null          # scene folder / id; null = the root itself
split: null          # for batch runs: train | val | test
depth_scale: null    # null = the format's own (override if your export differs)
intrinsics: null     # null = the format's own, or {fx: .., fy: .., cx: .., cy: ..}
max_depth: null      # metres; farther depth is treated as invalid
stride: null         # take every n-th frame
max_frames: null
on_bad_frame: error  # error | skip (skipped frames are counted in metrics.json)
