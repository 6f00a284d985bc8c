"""regsplatfacto: geometry-aware Gaussian splatting (splatfacto + MVS depth/normal and LiDAR Chamfer
losses) as a nerfstudio plugin, with a pure-PyTorch rasterizer for CPU-only machines."""

__version__ = "0.1.0"
