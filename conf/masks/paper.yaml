# The paper's propagation rules as written (PropagationParams.paper()): fixed classes and raw
# probabilities, plain IoU, masks on R*, detections without geometric support left out of the map,
# each keyframe as the map stood after it. Select with `semrecon run masks=paper`.
defaults:
  - default
  - _self_

rule: paper
view_discount: 0.0
iou_domain: all
support: filtered
unsupported: drop
t_create: 0.9
final_pass: false
fill_from_map: false
