# reloc-eval --config configs/eval/refined.yaml --map … --retrieval … --runs … --out …
#
# The paper's comparison plus render-and-compare refinement of 6DGS `improved` and of PnP
# (reloc/pose/refine.py), each from its own estimate and kept only when a render verifies it.
# Its rounds and acceptance: eval.refine (reloc-eval --help).
eval:
  methods: [6dgs-improved, 6dgs-paper, pnp, 6dgs-improved-refined, pnp-refined]
