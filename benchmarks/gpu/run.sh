#!/bin/bash
# Run the GPU benchmarks as named steps, from the repository root on the GPU machine:
#   WHEELHOUSE=/path/to/wheelhouse OUT=outputs/gpu bash benchmarks/gpu/run.sh STEP...
# It installs the wheelhouse first (install.sh), writes $OUT/environment.txt (date, commit, GPU,
# Python and torch), then runs the steps in order; each writes STEP.log and its JSON under $OUT.
#   build          gsplat's JIT build, timed; the extension goes to $OUT/gsplat_cuda.so (copy it into
#                  the wheelhouse so that later installs load it instead of building)
#   parity         benchmarks.raster_gpu_parity: the torch rasterizer against gsplat's CUDA kernels
#   loss-graph     benchmarks.loss_graph_parity: the geometric losses as CUDA graphs against eager
#   train METHOD   benchmarks.train_timing on $WORK/world/$SUBMAP: $STEPS (20000) steps, then Table I;
#                  extra arguments in $SET (e.g. "--set pipeline.model.max_gaussians=400000")
#   sixdgs-s3li    a 6DGS module (reloc-6dgs defaults, the paper's size) trained on the last
#                  `train regsplatfacto` run, then benchmarks.sixdgs_pose on its submap's keyframes and
#                  queries; $SIXDGS_ARGS go to reloc-6dgs. Measure accuracy with SUBMAP=submap_018:
#                  every query relevant to submap_010 is a reverse or crossing pass
#   sixdgs-demo    benchmarks.sixdgs_pose of $WHEELHOUSE/demo/effnet_lite0.pt on the demo submap it was
#                  trained on ($WHEELHOUSE/demo/bundle); MODULES="A.pt B.pt" times other modules trained
#                  on that submap (sixdgs_demo_A.json, ...). Needs no gsplat
#   pnp            benchmarks.pnp_matchers: ALIKED + LightGlue on the GPU, on $WORK/world
#   throughput     benchmarks.train_throughput: reloc-train with K = $KS (default "1 2 3 4") runs of
#                  $METHOD (default regsplatfacto) on one GPU at once, $STEPS steps each (the paper's
#                  schedule scaled), on the submaps $SUBMAPS of $WORK/map (one a run), which holds
#                  the bundles unpacked there earlier and those of this wheelhouse
# Settings: WHEELHOUSE, OUT (default outputs/gpu), SUBMAP (default submap_010), STEPS, SET, MODULES,
# SIXDGS_ARGS, SUBMAPS, KS, METHOD, DEV (default cuda), PY (default python3), WORK (default /tmp/reloc-gpu);
# COMMIT: the code's commit for environment.txt, where the copy's git history is not the code's own
# (default: git rev-parse, else the wheelhouse's commit.txt);
# TIME_LIMIT_S: when set, each step gets what is left of it, so a job's time limit cuts the last step
# short instead of the whole job; SKIP_INSTALL=1: use the current Python environment, only unpacking
# the bundle (a dry run on a CPU machine with the project's environment and DEV=cpu).
set -u
. benchmarks/gpu/functions.sh
. benchmarks/gpu/install.sh || exit 1
DEV=${DEV:-cuda}
OUT=${OUT:-outputs/gpu}
WH=${WHEELHOUSE:-}
mkdir -p "$OUT" || exit 1
{ date -u +"date: %Y-%m-%d %H:%M UTC"
  echo "code: ${COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || cat "$WH/commit.txt" 2>/dev/null)}"
  if command -v nvidia-smi >/dev/null; then nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; fi
  "$PY" -c 'import sys, torch; print("python", sys.version.split()[0], "torch", torch.__version__)' 2>/dev/null
} | tee "$OUT/environment.txt"

step() {  # step NAME CMD...: CMD's output to $OUT/NAME.log, cut at TIME_LIMIT_S less RESERVE_S when set
  local name=$1; shift
  if [ -n "${TIME_LIMIT_S:-}" ]; then
    local limit=$(( TIME_LIMIT_S - SECONDS - ${RESERVE_S:-0} ))
    [ "$limit" -gt 0 ] || { echo "== $name skipped: TIME_LIMIT_S reached"; return; }
    echo "== $name ($limit s left)"
    timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  else
    echo "== $name"
    "$@" > "$OUT/$name.log" 2>&1
  fi
  echo "$name rc=$?"; tail -n 14 "$OUT/$name.log"
}
last_run() { ls -t "$WORK"/runs/"$SUBMAP"/regsplatfacto/*/config.yml 2>/dev/null | head -1; }
need_wheelhouse() { [ -n "$WH" ] || { echo "$1 needs WHEELHOUSE" >&2; exit 1; }; }

while [ $# -gt 0 ]; do
  case $1 in
    build) gsplat_build_to "$OUT" || exit 1 ;;
    parity) step parity "$PY" -m benchmarks.raster_gpu_parity --json "$OUT/parity.json" ;;
    loss-graph) step loss_graph "$PY" -m benchmarks.loss_graph_parity --json "$OUT/loss_graph_parity.json" ;;
    train) [ $# -ge 2 ] || { echo "train needs a METHOD" >&2; exit 2; }
           shift
           # shellcheck disable=SC2086  # SET holds several arguments
           step "train_$1" "$PY" -m benchmarks.train_timing --data "$WORK/world/$SUBMAP" --methods "$1" \
             --steps "${STEPS:-20000}" --out "$WORK/runs" --partial "$OUT/partial.json" --json "$OUT/train_$1.json" ${SET:-} ;;
    sixdgs-s3li) cfg=$(last_run); [ -n "$cfg" ] || { echo "no regsplatfacto run under $WORK/runs/$SUBMAP" >&2; exit 1; }
                 # shellcheck disable=SC2086
                 RESERVE_S=60 step sixdgs_train "$PY" -m reloc.cli.sixdgs --run "$cfg" --device "$DEV" ${SIXDGS_ARGS:-}
                 step sixdgs_s3li "$PY" -m benchmarks.sixdgs_pose --module "$(dirname "$cfg")/sixdgs/effnet_lite0.pt" \
                   --world "$WORK/world" --submap "$SUBMAP" --device "$DEV" --json "$OUT/sixdgs_s3li.json" ;;
    sixdgs-demo) need_wheelhouse sixdgs-demo
                 demo=$("$PY" -m benchmarks.gpu.bundle submap "$WH/demo/bundle") || exit 1
                 unpack_world "$WH/demo/bundle" "$WORK/world_demo" "$demo" || exit 1
                 for m in ${MODULES:-$WH/demo/effnet_lite0.pt}; do
                   n=sixdgs_demo; [ "$m" = "$WH/demo/effnet_lite0.pt" ] || n=sixdgs_demo_$(basename "$m" .pt)
                   step "$n" "$PY" -m benchmarks.sixdgs_pose --module "$m" --world "$WORK/world_demo" \
                     --submap "$demo" --device "$DEV" --json "$OUT/$n.json"
                 done ;;
    pnp) step pnp "$PY" -m benchmarks.pnp_matchers --world "$WORK/world" --matchers aliked-lightglue \
           --device "$DEV" --json "$OUT/pnp_gpu.json" ;;
    throughput) need_wheelhouse throughput
                [ -n "${SUBMAPS:-}" ] || { echo "throughput needs SUBMAPS (bundles under $WH/bundles)" >&2; exit 2; }
                # Only the bundles $WORK/map lacks are unpacked into it.
                bundles=""
                for s in $SUBMAPS; do
                  [ -d "$WORK/map/$s" ] && continue
                  [ -d "$WH/bundles/$s" ] || { echo "throughput: no bundle $WH/bundles/$s and no $WORK/map/$s" >&2; exit 1; }
                  bundles="$bundles $WH/bundles/$s"
                done
                # shellcheck disable=SC2086  # the lists hold several words
                [ -z "$bundles" ] || "$PY" -m benchmarks.gpu.bundle unpack $bundles "$WORK/map" || exit 1
                # shellcheck disable=SC2086
                step throughput "$PY" -m benchmarks.train_throughput --map "$WORK/map" --submaps $SUBMAPS \
                  --ks ${KS:-1 2 3 4} --method "${METHOD:-regsplatfacto}" --steps "${STEPS:-20000}" \
                  --device "$DEV" --out "$WORK/throughput" --json "$OUT/throughput.json" ;;
    *) echo "unknown step $1 (build, parity, loss-graph, train METHOD, sixdgs-s3li, sixdgs-demo, pnp, throughput)" >&2; exit 2 ;;
  esac
  shift
done
