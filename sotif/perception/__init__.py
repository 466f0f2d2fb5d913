"""Perception: detector backends, per-member NMS, BSAS-excl merging, SOTIF entropy, rendering."""
