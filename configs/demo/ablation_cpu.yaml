# reloc-demo --config configs/demo/ablation_cpu.yaml
#
# Table I on the CPU: all six regsplatfacto variants (the paper's ablation rows) trained on the
# `small` world's best-covered submap with the demo's `cpu` profile (reloc/presets.py), then Table I,
# retrieval and the pose evaluation of every variant (reloc-eval's default methods: 6DGS both modes,
# PnP, pnp-else-textured). Everything else as `make demo`.
out: outputs/ablation_cpu
profile: cpu
submaps: [submap_000]  # the best-covered one (the demo's default adds its neighbour)
methods:
  - regsplatfacto-photo
  - regsplatfacto-lidar
  - regsplatfacto-mvsa
  - regsplatfacto-mvsa-lidar
  - regsplatfacto-chamfer-lidar
  - regsplatfacto
