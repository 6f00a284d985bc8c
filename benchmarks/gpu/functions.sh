# Settings and functions shared by install.sh and run.sh (sourced by both).
export PY=${PY:-python3}             # the GPU machine's Python 3.12
export WORK=${WORK:-/tmp/reloc-gpu}  # installed packages, unpacked worlds, training runs
export SUBMAP=${SUBMAP:-submap_010}  # the bundle under $WHEELHOUSE/bundles/ unpacked as $WORK/world
unpack_world() {  # unpack_world BUNDLE WORLD SUBMAP: the one-submap world WORLD, unless it holds SUBMAP already
  [ -d "$2/$3" ] && return 0
  rm -rf "$2"  # it may hold another bundle's world
  "$PY" -m benchmarks.gpu.bundle unpack "$1" "$2" >/dev/null
}
unpack_map() {  # unpack_map WHEELHOUSE SUBMAP...: add to the world $WORK/map the bundles of those it lacks
  local wh=$1 bundles="" s; shift
  for s in "$@"; do
    [ -d "$WORK/map/$s" ] && continue
    [ -d "$wh/bundles/$s" ] || { echo "no bundle $wh/bundles/$s and no $WORK/map/$s" >&2; return 1; }
    bundles="$bundles $wh/bundles/$s"
  done
  # shellcheck disable=SC2086  # several bundles
  [ -z "$bundles" ] || "$PY" -m benchmarks.gpu.bundle unpack $bundles "$WORK/map" >/dev/null
}
gsplat_build_to() {  # JIT-build gsplat's CUDA extension (timed) and copy it to $1/gsplat_cuda.so
  "$PY" benchmarks/gpu/prebuilt_gsplat.py build "$1/gsplat_cuda.so"
}
