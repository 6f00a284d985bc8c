"""The `metric-submap` nerfstudio dataparser, its dataset with MVS priors, and LiDAR seed colours (the
submap format itself is `splatmap.submap`)."""
