# R_rgb / R_p from a YOLOv8-seg / YOLO11-seg ONNX export (`yolo export model=yolo11n-seg.pt
# format=onnx`) run on the CPU by onnxruntime (tasks/segmenter_model.py). Weights are read only
# from `path` (nothing is downloaded); replacing the file recomputes the step (its bytes are in the key).
backend: model
path: ???               # the .onnx file
class_map: null         # CSV model_index -> nyu40_id; null = tasks/data/coco_to_nyu40.csv (COCO 80)
score_threshold: 0.25   # best class score a detection needs (Ultralytics' default conf)
iou_threshold: 0.7      # class-aware NMS (Ultralytics' default)
mask_threshold: 0.5     # on sigmoid(coefficients @ prototypes)
input_size: 640         # the export's square input; null = read it from the model
max_detections: 100
threads: 1              # onnxruntime intra-op threads
