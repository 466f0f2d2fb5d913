#!/bin/sh
# The 5-member YOLOv5n Deep Ensemble of the paper's recipe, scaled to a CPU: fine-tuned from the
# official COCO yolov5n.pt on coco128 with seeds 0-4, then run on the PeSOTIF samples in PeSOTIF's
# taxonomy (COCO classes mapped by name). Resumable: rerun to finish an interrupted ensemble.
#   sh examples/yolov5n-coco128-ensemble.sh          (from the repository root)
set -eu
SOTIF=${SOTIF:-python -m sotif}
SHARED=${SHARED:-../shared}
OUT=${OUT:-out/ensembles/yolov5n-coco128}
$SOTIF ensemble train --model "$SHARED/models/yolov5n.pt" --trust-checkpoint --data examples/coco128.yaml \
    --out "$OUT" --members 5 --seed 0 --epochs 10 --imgsz 320 --batch 16 --export-imgsz 640
$SOTIF ensemble evaluate --ensemble "$OUT/ensemble.json" --dataset "$SHARED/data/pesotif-samples" \
    --classes pesotif --save-detections "$OUT/pesotif-detections.jsonl" --quiet > "$OUT/pesotif.json"
echo "ensemble: $OUT/ensemble.json  PeSOTIF report: $OUT/pesotif.json"
