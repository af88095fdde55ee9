# semrecon train: SemanticReconNet on synthetic scenes reconstructed by the cached flow.
# The scene groups are `semrecon run`'s (conf/config.yaml) with ground-truth poses (targets come
# from the ground-truth mesh) and the oracle segmenter (the paper trains on ground-truth 2D labels).
defaults:
  - config
  - override tracker: groundtruth
  - override keyframes: every_n
  - override segmenter: oracle
  - _self_

dataset:             # training scenes: half the demo's resolution, fewer frames (CPU budget)
  num_frames: 100
  width: 320
  height: 240

runner:
  orchestrator: none
  progress: false

train:
  scenes: [1000, 1001]       # synthetic seeds (the demo scene is seed 0)
  val_scenes: [2000]
  network: small-fine-pts    # preset of tasks/nn/network_config.py: paper, mid, small, small-fine,
                             # small-fine-pts (the shipped file's), tiny, ...; a -3d suffix: 3D branch only;
                             # then -sn: the 3D branch normalised per scene (MinkUNetConfig.norm)
  epochs: 10
  lr: 0.01                   # SGD, as the paper
  lr_schedule: constant      # constant (the paper) | poly (lr (1 - i/T)^0.9) | cosine, over T = all
                             # iterations; a non-constant schedule ties a resumed run to train.epochs
  momentum: 0.9
  class_balance: 0.0         # cross-entropy class weights proportional to frequency^-b (0: unweighted;
                             # wall + floor are ~76 % of the voxels: benchmarks/overfit.py)
  mask_views: 0.0            # share of a scene's training iterations whose views are the masks of
                             # train.mask_segmenter (the consistent masks, with their probabilities)
                             # instead of ground-truth labels: the network meets wrong masks in
                             # training (0: ground truth only, the paper). Costs each training scene
                             # a run of the segment and masks steps (cached).
  mask_segmenter: simulated  # a conf/segmenter group
  weight_decay: 0.0001
  batch_scenes: 1            # scenes per iteration
  num_views: 5               # random keyframes per scene per iteration (spread ones at evaluation)
  seed: 0
  target_distance_m: 0.05    # a mesh vertex takes the label of the nearest GT vertex this near
  checkpoint_dir: ${paths.outputs}/train/${train.network}-seed${train.seed}  # resume state, metrics.csv
  checkpoint_every: 20       # iterations between mid-epoch checkpoints (0: epoch ends only)
  resume: true               # continue from checkpoint_dir/last.pt when it is there
  export: ${train.checkpoint_dir}/model.pt  # the model (tasks/nn/checkpoints.py format)
  progress: true
  augment:                   # training-time augmentation (tasks/nn/training.py Augment), drawn from
                             # the training generator (a resumed run stays bit-identical); evaluation
                             # never augments. All zero / false: the run of the scenes as they are.
                             # Defaults = the recipe of checkpoints/synthetic_small.pt (geometric
                             # only; colour / view-count augmentation lowered val mIoU there, see
                             # checkpoints/README.md).
    rotate: true             # random angle about the vertical (z) axis: voxels (re-voxelised from
                             # the mesh vertices) and the views' camera-to-world poses alike
    scale: 0.1               # random scale in [1 - s, 1 + s] of the world (poses' translations and
                             # depth with it; 0: off)
    color_shift: 0.0         # per-channel colour translation, uniform in [-c, c] ([0, 1] units)
    color_noise: 0.0         # per-voxel Gaussian colour noise (std)
    color_drop: 0.0          # probability that a scene's colours are replaced by their mean
                             # (geometry and the 2D branch must classify it)
    random_view_count: false # views per scene uniform in 1..num_views (false: num_views)

hydra:
  run:
    dir: ${paths.outputs}/train_runs/${now:%Y-%m-%d}/${now:%H-%M-%S-%f}
  help:
    header: |
      semrecon train [OVERRIDES]: SemanticReconNet (MinkUNet + SP-Block) trained on synthetic scenes
      that the cached flow reconstructs (ground-truth poses, ground-truth 2D labels as views).
      The scene groups are those of `semrecon run`; the training options are under train.*.
    footer: |
      Examples:
        semrecon train                                   # 2 scenes, the small-fine-pts preset, 10 epochs
        semrecon train 'train.scenes=[1000,1001,1002]' 'train.val_scenes=[2000]' train.epochs=60
        semrecon train train.network=small-3d            # the 3D branch alone (ablation baseline)
        semrecon train train.network=paper               # the paper's channel sizes (a GPU's work)
      A rerun reuses the scenes (store) and resumes train.checkpoint_dir/last.pt (train.resume).
