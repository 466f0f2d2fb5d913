"""Evaluation: the PeSOTIF protocol (ACR, FAR, CQS, UQS), COCO mAP, threshold calibration, reports."""
