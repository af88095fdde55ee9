# @package _global_
# semrecon run -m +sweep=mask_thresholds: t_iou x t_p1 of the semantic propagation, 12 members.
# Only masks, mask_score and labels depend on them: frames, poses, tsdf, score and segment are
# computed by the first member and reused by the 11 others.
hydra:
  sweeper:
    params:
      masks.t_iou: 0.3,0.4,0.5
      masks.t_p1: 0.8,0.85,0.9,0.95
