"""Detector backends: each turns an image into raw candidates with full class vectors."""
