# R_rgb / R_p from the dataset's 2D labels corrupted as real detectors fail on partial views
# (tasks/segmentation/segmenter_sim.py, version 1; its default strength 0.5 is fixed). Needs 2D labels.
backend: simulated
seed: 0
strength: 0.5
