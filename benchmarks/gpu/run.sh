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
#   pnp            benchmarks.pnp_matchers: ALIKED + LightGlue on the GPU, on $WORK/world; $PNP_ARGS go to
#                  it (e.g. "--compile")
#   throughput     benchmarks.train_throughput: reloc-train with K = $KS (default "1 2 3 4") runs of
#                  $METHOD (default regsplatfacto) on one GPU at once, $STEPS steps each (the paper's
#                  schedule scaled), on the submaps $SUBMAPS of $WORK/map (one a run), which holds
#                  the bundles unpacked there earlier and those of this wheelhouse
#   revisits       reloc-train of $METHODS (default "regsplatfacto-photo regsplatfacto") on the submaps
#                  $SUBMAPS of $WORK/map with the paper's profile, $STEPS steps, $K (default 2) runs on the
#                  GPU at once, each with its paper-sized 6DGS module; then reloc-recon (Table I) and
#                  reloc-eval with oracle retrieval and $EVAL_METHODS. A step cut short (TIME_LIMIT_S)
#                  stops the training as Ctrl-C does; the step run again resumes it, then evaluates
#                  (the evaluation resumes too). $TRAIN_ARGS and $EVAL_ARGS add options; RECON=0
#                  leaves Table I out (the evaluation's report then has none)
# Settings: WHEELHOUSE, OUT (default outputs/gpu), SUBMAP (default submap_010), STEPS, SET, PNP_ARGS, MODULES,
# SIXDGS_ARGS, SUBMAPS, KS, METHOD, METHODS, K, EVAL_METHODS, TRAIN_ARGS, EVAL_ARGS, RECON, DEV (default
# cuda), PY (default python3), WORK (default /tmp/reloc-gpu);
# COMMIT: the code's commit for environment.txt, where the copy's git history is not the code's own
# (default: git rev-parse, else the wheelhouse's commit.txt);
# TIME_LIMIT_S: when set, each step gets what is left of it, so a job's time limit cuts the last step
# short instead of the whole job; SKIP_INSTALL=1: use the current Python environment, only unpacking
# the bundle (a dry run on a CPU machine with the project's environment and DEV=cpu).
set -u
. benchmarks/gpu/functions.sh
. benchmarks/gpu/install.sh || exit 1
DEV=${DEV:-cuda}
export COLUMNS=${COLUMNS:-160}  # rich tables in the logs at full width
OUT=${OUT:-outputs/gpu}
WH=${WHEELHOUSE:-}
mkdir -p "$OUT" || exit 1
{ date -u +"date: %Y-%m-%d %H:%M UTC"
  echo "code: ${COMMIT:-$(git rev-parse --short HEAD 2>/dev/null || cat "$WH/commit.txt" 2>/dev/null)}"
  if command -v nvidia-smi >/dev/null; then nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader; fi
  "$PY" -c 'import sys, torch; print("python", sys.version.split()[0], "torch", torch.__version__)' 2>/dev/null
} | tee "$OUT/environment.txt"

step() {  # step NAME CMD...: CMD's output to $OUT/NAME.log, cut at TIME_LIMIT_S less RESERVE_S when set; CMD's status
  local name=$1 rc; shift
  if [ -n "${TIME_LIMIT_S:-}" ]; then
    local limit=$(( TIME_LIMIT_S - SECONDS - ${RESERVE_S:-0} ))
    [ "$limit" -gt 0 ] || { echo "== $name skipped: TIME_LIMIT_S reached"; return 124; }
    echo "== $name ($limit s left)"
    # INT=1: stopped with SIGINT (a Ctrl-C), for commands that stop cleanly and resume later.
    timeout ${INT:+-s INT -k 60} "$limit" "$@" > "$OUT/$name.log" 2>&1
  else
    echo "== $name"
    "$@" > "$OUT/$name.log" 2>&1
  fi
  rc=$?; echo "$name rc=$rc"; tail -n 14 "$OUT/$name.log"; return $rc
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
    pnp) # shellcheck disable=SC2086  # PNP_ARGS holds several arguments
         step pnp "$PY" -m benchmarks.pnp_matchers --world "$WORK/world" --matchers aliked-lightglue \
           --device "$DEV" --json "$OUT/pnp_gpu.json" ${PNP_ARGS:-} ;;
    throughput) [ -n "${SUBMAPS:-}" ] || { echo "throughput needs SUBMAPS (bundles under $WH/bundles)" >&2; exit 2; }
                # shellcheck disable=SC2086  # the lists hold several words
                unpack_map "$WH" $SUBMAPS || exit 1
                # shellcheck disable=SC2086
                step throughput "$PY" -m benchmarks.train_throughput --map "$WORK/map" --submaps $SUBMAPS \
                  --ks ${KS:-1 2 3 4} --method "${METHOD:-regsplatfacto}" --steps "${STEPS:-20000}" \
                  --device "$DEV" --out "$WORK/throughput" --json "$OUT/throughput.json" ;;
    revisits) [ -n "${SUBMAPS:-}" ] || { echo "revisits needs SUBMAPS (bundles under $WH/bundles)" >&2; exit 2; }
              # shellcheck disable=SC2086
              unpack_map "$WH" $SUBMAPS || exit 1
              # reloc-train resumes what an earlier call left (a run from its latest checkpoint), so a
              # time limit only splits the work: SIGINT stops it as Ctrl-C does, losing no checkpoint.
              # shellcheck disable=SC2086
              INT=1 step revisits_train "$PY" -m reloc.cli.train --map "$WORK/map" --submaps $SUBMAPS \
                --methods ${METHODS:-regsplatfacto-photo regsplatfacto} --profile paper --steps "${STEPS:-20000}" \
                --jobs-per-gpu "${K:-2}" --checkpoints 40 --device "$DEV" --out "$WORK/revisits" ${TRAIN_ARGS:-}
              trained=$?
              cp "$WORK/revisits/index.json" "$OUT/revisits_index.json" 2>/dev/null
              [ "$trained" = 0 ] || { echo "revisits: training not finished (rc=$trained); the step again resumes it"; shift; continue; }
              # Table I of every run (held-out keyframes, Chamfer to the LiDAR), then the ladder's rung
              # without retrieval errors: each query against its relevant submaps only.
              configs=$("$PY" -c 'import sys; from pathlib import Path; from reloc.train.runs import finished_runs
print(*finished_runs(Path(sys.argv[1])).values())' "$WORK/revisits") || exit 1
              # shellcheck disable=SC2086
              # Kept per set of runs, so other METHODS, SUBMAPS or STEPS get their own Table I.
              recon=$WORK/revisits_recon_$(echo "$configs" | sha1sum | cut -c1-12).json
              recon_args=()
              if [ "${RECON:-1}" = 1 ]; then
                [ -f "$recon" ] || step revisits_recon "$PY" -m reloc.cli.recon --checkpoints $configs \
                  --out "$recon" || { shift; continue; }
                cp "$recon" "$OUT/revisits_recon.json"
                recon_args=(--recon "$recon")
              fi
              # shellcheck disable=SC2086
              INT=1 step revisits_eval "$PY" -m reloc.cli.eval --map "$WORK/map" --runs "$WORK/revisits" \
                "${recon_args[@]}" \
                --eval.retrieval oracle --eval.methods ${EVAL_METHODS:-6dgs-paper 6dgs-improved pnp pnp-refined novel-pnp novel-pnp-textured novel-pnp-textured-refined} \
                --eval.device "$DEV" --out "$WORK/revisits_eval" ${EVAL_ARGS:-}
              for f in summary.json report.md pose_errors_per_rank.png results.jsonl view_quality.jsonl; do
                cp "$WORK/revisits_eval/$f" "$OUT/revisits_$f" 2>/dev/null; done ;;
    *) echo "unknown step $1 (build, parity, loss-graph, train METHOD, sixdgs-s3li, sixdgs-demo, pnp, throughput, revisits)" >&2; exit 2 ;;
  esac
  shift
done
