# The dataset's ground-truth poses (frames without one are left out of fusion and counted).
method: groundtruth
