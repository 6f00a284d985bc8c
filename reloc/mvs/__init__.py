"""MVS depth and normal priors for the keyframes of each submap (`reloc-mvs`)."""
