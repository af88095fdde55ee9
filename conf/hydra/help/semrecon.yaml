app_name: semrecon
header: |
  semrecon run [OVERRIDES]: one RGB-D scene -> camera poses -> TSDF mesh -> scores, as cached steps.
  With no overrides it runs the embedded synthetic room (exact ground truth).
footer: |
  Examples:
    semrecon run                                     # synthetic room, ICP tracker
    semrecon run tracker=groundtruth tsdf.voxel_size=0.01
    semrecon run -m tsdf.voxel_size=0.02,0.04        # a sweep (Hydra multirun)
    semrecon run dataset=redwood dataset.root=/data/livingroom1/clean_211frames \
        scoring.reference_trajectory=/data/livingroom1/clean_211frames/open3d_estimated_trajectory.log
    semrecon run dataset=scannet dataset.root=/data/scannet dataset.scene=scene0000_00
  Artifacts live in paths.store (local path or fsspec URL); a rerun reuses every step whose inputs
  and config subtree are unchanged. Show the composed config with --cfg job.
template: |
  ${hydra.help.header}
  Config groups (choose one with GROUP=OPTION):
  $APP_CONFIG_GROUPS
  Groups:
    dataset    where frames come from: synthetic (default), scannet, rscan, tum, icl_nuim,
               sevenscenes, redwood, replica (set dataset.root, dataset.scene)
    tracker    pose estimation: icp (default: numba point-to-plane ICP, frame-to-keyframe),
               rgbd_odometry (Open3D multi-scale hybrid odometry), groundtruth, file
               (import a trajectory: tracker.path=<TUM txt | .log | ScanNet pose/>)
    keyframes  keyframe selection for the semantic steps: motion, every_n
    tsdf       TSDF fusion + marching cubes (voxel_size, trunc_voxels, depth_max, ...)
    segmenter  learned masks R_rgb: simulated (default), oracle, model (YOLO-seg ONNX at segmenter.path), none; oracle/simulated need 2D labels
    masks      R_d + R* + the sparse semantic object map (t_iou, t_p1, t_p2, ...); masks=paper: the rules as written
    fusion     label fusion of the consistent masks onto the mesh (count | bayes votes)
    network    the 2D-3D network's inference (network.checkpoint=<file>; masks, num_views, view_selection, classes)
    scoring    ATE/RPE and reconstruction accuracy/completeness/F-score settings
    paths      store (artifact root) and outputs (run folders)
    runner     orchestrator (prefect | none), progress (bars in the driver, log lines from workers: runner.frame_progress, runner.progress_log_s),
               live_mapping (TSDF fused while tracking: auto | process | thread | off)
    experiment named deltas of the defaults (e.g. experiment=exact)
    sweep      declared sweeps, run with -m (e.g. -m +sweep=voxel_size)

  Steps (flows/pipeline.py; each step <- its upstream steps [the config in its cache key]):
  ${semrecon_step_graph:}

  == Config ==
  $CONFIG
  ${hydra.help.footer}
