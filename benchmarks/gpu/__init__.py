"""Running the GPU benchmarks on an offline CUDA machine: wheelhouse, install, named steps (README.md)."""
