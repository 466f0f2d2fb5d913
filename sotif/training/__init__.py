"""Torch-side tooling, imported only by the commands that need it: checkpoint loading, ONNX export,
training YOLO Deep Ensembles, and the built-in ensemble's recipe and model card."""
