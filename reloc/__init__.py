"""reloc: relocalization against trained Gaussian-splat submaps."""
