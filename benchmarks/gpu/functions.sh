# Settings and functions shared by install.sh and run.sh (sourced by both).
export PY=${PY:-python3}             # the GPU machine's Python 3.12
export WORK=${WORK:-/tmp/reloc-gpu}  # installed packages, unpacked worlds, training runs
export SUBMAP=${SUBMAP:-submap_010}  # the bundle under $WHEELHOUSE/bundles/ unpacked as $WORK/world
unpack_world() {  # unpack_world BUNDLE WORLD SUBMAP: the one-submap world WORLD, unless it holds SUBMAP already
  [ -d "$2/$3" ] && return 0
  rm -rf "$2"  # it may hold another bundle's world
  "$PY" -m benchmarks.gpu.bundle unpack "$1" "$2" >/dev/null
}
gsplat_build_to() {  # JIT-build gsplat's CUDA extension (timed) and copy it to $1/gsplat_cuda.so
  "$PY" benchmarks/gpu/prebuilt_gsplat.py build "$1/gsplat_cuda.so"
}
