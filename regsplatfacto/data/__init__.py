"""Submap data: the on-disk format, its validation, and the `metric-submap` nerfstudio dataparser."""
