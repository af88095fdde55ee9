# The embedded default: a seeded synthetic room with exact ground truth (tasks/synthetic).
name: synthetic
seed: 0
num_frames: 150
width: 640
height: 480
noise: true          # Kinect-like depth noise, holes and range limit; false = exact depth
on_bad_frame: error  # error | skip (skipped frames are counted in metrics.json)
