#!/bin/bash
# The GPU benchmarks as steps of device calls: `bash benchmarks/gpu/lease.sh STEP...`, from the
# repository root on the device machine (docs/benchmarks.md, "Running the GPU benchmarks").
#   build          gsplat's JIT build, timed; the .so goes to $OUT (save it as .gpu/gsplat_cuda.so)
#   parity         benchmarks.raster_gpu_parity
#   sixdgs-demo    benchmarks.sixdgs_pose on the demo module: carry .gpu6/effnet_lite0.pt and the
#                  demo world's submap it was trained on, packed by benchmarks/gpu/bundle.py as .gpu6/bundle
#                  (not the whole .gpu6: with .gpu/whl1 it is over the 64 MiB carry; prepare.sh prints the lists);
#                  MODULES="A.pt B.pt" times other modules trained on that submap (sixdgs_demo_A.json, ...)
#   train METHOD   benchmarks.train_timing, $STEPS (20000) steps with Table I, extra args in $SET
#   sixdgs-s3li    the 6DGS module (default size) of the last regsplatfacto run, then its evaluation
#                  (needs the EfficientNet-Lite0 wheels: .gpu/whl1 holds them, else carry .gpu6/whl)
#                  (on submap_010 every relevant query is a reverse or crossing pass: time it there, but
#                  measure accuracy with SUBMAP=submap_018, which has same-direction queries)
#   pnp            benchmarks.pnp_matchers, ALIKED + LightGlue on the GPU (.gpu/pnp_site.tar.xz)
# Each step writes its log and JSON under $OUT. A step is given what is left of $BUDGET_S (default
# 590 s, the call's limit less a margin), so a late step is cut short instead of the whole call.
# SUBMAP (default submap_010) picks the bundle under .gpu/bench/ that setup_site.sh unpacks as /tmp/world.
# LEASE_SETUP=/dev/null skips the device set-up (a dry run on a machine that has everything installed).
set -u
. benchmarks/gpu/functions.sh
. "${LEASE_SETUP:-benchmarks/gpu/setup_site.sh}" || exit 1
DEV=${DEV:-cuda}
left() { echo $(( ${BUDGET_S:-590} - SECONDS )); }
step() { local name=$1; shift; echo "== $name ($(left) s left)"
         [ "$(left)" -gt 0 ] || { echo "$name skipped: no time left"; return; }
         timeout "$(left)" "$@" > "$OUT/$name.log" 2>&1; echo "$name rc=$?"; tail -n 14 "$OUT/$name.log"; }
last_run() { ls -t /tmp/runs/$SUBMAP/regsplatfacto/*/config.yml 2>/dev/null | head -1; }

while [ $# -gt 0 ]; do
  case $1 in
    build) gsplat_build_to "$OUT" || exit 1 ;;
    parity) step parity python3 -m benchmarks.raster_gpu_parity --json "$OUT/parity.json" ;;
    sixdgs-demo) demo=$(python3 -m benchmarks.gpu.bundle submap .gpu6/bundle) || exit 1
                 unpack_world .gpu6/bundle /tmp/world_demo "$demo" || exit 1
                 for m in ${MODULES:-.gpu6/effnet_lite0.pt}; do
                   n=sixdgs_demo; [ "$m" = .gpu6/effnet_lite0.pt ] || n=sixdgs_demo_$(basename "$m" .pt)
                   step $n python3 -m benchmarks.sixdgs_pose --module "$m" --world /tmp/world_demo \
                     --submap "$demo" --device "$DEV" --json "$OUT/$n.json"
                 done ;;
    train) shift; step "train_$1" python3 -m benchmarks.train_timing --data /tmp/world/$SUBMAP --methods "$1" \
             --steps "${STEPS:-20000}" --out /tmp/runs --partial "$OUT/partial.json" --json "$OUT/train_$1.json" ${SET:-} ;;
    sixdgs-s3li) cfg=$(last_run); [ -n "$cfg" ] || { echo "no regsplatfacto run under /tmp/runs"; exit 1; }
                 BUDGET_S=$(( ${BUDGET_S:-590} - 60 )) step sixdgs_train python3 -m reloc.cli.sixdgs --run "$cfg" \
                   --device "$DEV" ${SIXDGS_ARGS:-}
                 step sixdgs_s3li python3 -m benchmarks.sixdgs_pose --module "$(dirname "$cfg")/sixdgs/effnet_lite0.pt" \
                   --world /tmp/world --submap $SUBMAP --device "$DEV" --json "$OUT/sixdgs_s3li.json" ;;
    pnp) mkdir -p /tmp/pnpsite && tar -C /tmp/pnpsite -xJf .gpu/pnp_site.tar.xz || exit 1
         PYTHONPATH=/tmp/pnpsite:$PYTHONPATH step pnp python3 -m benchmarks.pnp_matchers --world /tmp/world \
           --matchers aliked-lightglue --device "$DEV" --json "$OUT/pnp_gpu.json" ;;
    *) echo "unknown step $1"; exit 2 ;;
  esac
  shift
done
