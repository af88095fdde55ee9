# R_rgb / R_p from a YOLO instance-segmentation ONNX export run on the CPU by onnxruntime
# (tasks/segmentation/segmenter_model.py): YOLOv8/YOLO11-seg (`yolo export model=yolo11n-seg.pt format=onnx`) or
# YOLOv5/YOLOv7-seg (`python export.py --weights yolov5s-seg.pt --include onnx`); docs/segmenter_exports.md.
# Weights are read only from `path` (nothing is downloaded); replacing the file recomputes the step (its bytes are in the key).
backend: model
path: ???               # the .onnx file
layout: auto            # auto (from the output shapes) | v8 (1, 4+nc+32, A) | v5 (1, A, 5+nc+32) with objectness
class_map: null         # CSV model_index -> nyu40_id; null = tasks/segmentation/data/coco_to_nyu40.csv (COCO 80)
score_threshold: 0.25   # best class score a detection needs (Ultralytics' default conf); v5: objectness x class
iou_threshold: 0.7      # class-aware NMS (Ultralytics' default; YOLOv5's detect.py uses 0.45)
mask_threshold: 0.5     # on sigmoid(coefficients @ prototypes)
input_size: 640         # the export's square input; null = read it from the model
max_detections: 100
threads: 1              # onnxruntime intra-op threads
