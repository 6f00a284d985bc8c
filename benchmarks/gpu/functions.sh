# The GPU harness's shell functions, sourced by setup_site.sh and lease.sh (so that lease.sh has them
# when LEASE_SETUP skips the device set-up), and the submap they work on.
export SUBMAP=${SUBMAP:-submap_010}  # the bundle under .gpu/bench/ unpacked as /tmp/world
unpack_world() {  # unpack_world BUNDLE WORLD SUBMAP: the one-submap world WORLD, unless it holds SUBMAP already
  [ -d "$2/$3" ] && return 0
  rm -rf "$2"  # a warm machine may hold another bundle's world
  python3 -m benchmarks.gpu.bundle unpack "$1" "$2" >/dev/null
}
gsplat_build_to() {  # JIT-build gsplat's CUDA extension (timed) and copy it to $1/gsplat_cuda.so
  python3 benchmarks/gpu/prebuilt_gsplat.py build "$1/gsplat_cuda.so"
}
