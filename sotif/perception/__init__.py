"""Perception: the Detector protocol, head layouts, detector backends, the ensemble runner, rendering."""
