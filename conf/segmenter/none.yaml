# No learned segmentation: the 2D semantic steps are not run.
backend: none
