"""The synthetic planetary-analog benchmark world generator (`reloc-synth`), stage by stage."""
