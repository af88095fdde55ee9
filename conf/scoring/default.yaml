# tasks/metrics/scoring.py
threshold_m: 0.05             # precision / recall / F-score distance
gt_density_per_m2: 2500       # ground-truth surface samples per m^2 (2 cm spacing)
visibility_frame_stride: 5    # frames used to decide which GT surface was observed
visibility_tolerance_m: 0.05  # depth test of that decision
visibility_max_depth: ${tsdf.depth_max}  # metres: surface seen only farther than TSDF fuses is not "observed"
rpe_delta_frames: 1
max_difference_s: 0.02        # timestamp association for reference trajectories
reference_trajectory: null    # a peer's trajectory to compare with (reported as ate_vs_reference_*)
seed: 0
