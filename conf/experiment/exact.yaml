# @package _global_
# Exactness check: noise-free synthetic depth and ground-truth poses.
defaults:
  - override /tracker: groundtruth
dataset:
  noise: false
