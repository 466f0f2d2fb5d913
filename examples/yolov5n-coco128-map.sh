#!/bin/sh
# The official YOLOv5n checkpoint through sotif: export to ONNX (checked against YOLOv5's output),
# `sotif detect` on coco128 at the usual mAP settings, COCO mAP of the saved detections against the
# labels (faster-coco-eval), and the 5-member latency benchmark on the same export.
#   sh examples/yolov5n-coco128-map.sh          (from the repository root)
set -eu
SOTIF=${SOTIF:-python -m sotif}
SHARED=${SHARED:-../shared}
OUT=${OUT:-out/yolov5n}
mkdir -p "$OUT"
$SOTIF ensemble export "$SHARED/models/yolov5n.pt" --trust-checkpoint -o "$OUT/yolov5n.onnx" --imgsz 640 \
    > "$OUT/export.json"
$SOTIF detect --models "$OUT/yolov5n.onnx" --source "$SHARED/data/coco128/images" --out "$OUT/detect" \
    --conf 0.001 --iou 0.6 --no-render --quiet
$SOTIF ensemble evaluate --dataset examples/coco128.yaml --detections "$OUT/detect/detections.jsonl" \
    > "$OUT/coco128-map.json"
$SOTIF bench ensemble --onnx "$OUT/yolov5n.onnx" --image "$SHARED/data/coco128/images/train/000000000009.jpg" \
    > "$OUT/bench-ensemble.json"
echo "export: $OUT/export.json  mAP: $OUT/coco128-map.json  benchmark: $OUT/bench-ensemble.json"
