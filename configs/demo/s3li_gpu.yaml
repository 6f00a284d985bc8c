# reloc-demo --config configs/demo/s3li_gpu.yaml          (on a machine with a CUDA GPU)
#
# The paper's setting on the S3LI-like world (reloc-synth s3li: 688x512 keyframes, a 1.5 km loop,
# 37 submaps of 40 m): the `paper` profile (reloc/presets.py: the methods' own 20,000-step schedule,
# the paper-sized 6DGS module, 1,500 steps), everything on CUDA. Two submaps to start with; list
# more under `submaps` for the full benchmark. One 20k-step regsplatfacto run took 4 min 46 s on
# one H200 (docs/results.md), so the twelve trainings here take about an hour. The paper retrieves with SALAD: add
# `descriptor: salad` when dino_salad.ckpt is in $RELOC_SALAD_WEIGHTS or the torch hub cache.
out: outputs/s3li_gpu
preset: s3li
submaps: [submap_010, submap_018]
methods:
  - regsplatfacto-photo
  - regsplatfacto-lidar
  - regsplatfacto-mvsa
  - regsplatfacto-mvsa-lidar
  - regsplatfacto-chamfer-lidar
  - regsplatfacto
profile: paper
device: cuda
top_k: 3
