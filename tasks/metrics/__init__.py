"""Scores: trajectory (ATE / RPE), mesh (accuracy, completeness), 2D masks, 3D semantics under the
ScanNet rules, the ground-truth-free mask agreement, the Table II layout, and the scoring step."""
