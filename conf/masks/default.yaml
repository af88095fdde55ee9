# R_d, R* and the sparse semantic object map (tasks/segmentation/geometric_segmentation.py, tasks/segmentation/segmenters.py,
# tasks/segmentation/semantic_map.py). t_iou / t_p1 / t_p2 as the paper; the other rules are the tuning measured
# by benchmarks/masks.py (see tasks/segmentation/semantic_objects.py:PropagationParams).
t_iou: 0.4
t_p1: 0.9
t_p2: 0.7
voxel_size_m: 0.05
rule: evidence         # evidence (tuned) | paper (the rules as written)
unsupported: detection # detection (tuned): detections R* drops reach the map through their R_rgb
                       #   pixels with valid depth | drop (the paper: they keep their own class)
t_create: 0.2          # rule evidence: discounted probability that starts an object (tuned)
fill_from_map: true    # unlabelled pixels inside a confident map object's re-projection o_i^rp take
                       #   its class: objects the detector missed in a view (tuned)
fill_segment_share: 0.5  # ... only inside R_d segments that o_i^rp covers more than this share of
final_pass: true       # relabel every keyframe with the finished map (offline use)
geometric:
  normal_smoothing_px: 3  # the module default 0 keeps ~11 % of pixels on noisy 320x240 depth
filter:
  min_support_share: 0.1
