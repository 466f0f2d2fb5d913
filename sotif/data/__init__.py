"""The readers and writers every stage uses: image and video sources, ground-truth datasets
(PeSOTIF, COCO, YOLO), detection records (JSONL) and ensemble manifests."""
