"""splatmap: the core both sides share. Camera and frame conventions (`camera`), the LiDAR cloud
as a nearest-neighbour index (`lidar`), and the on-disk formats side by side: a metric submap
folder (`submap`), a map's `map.json` / `queries.json` (`mapdata`), point clouds as PLY (`ply`).
It imports neither nerfstudio nor open3d, so the training side and GPU machines can use it."""
