# Source on the device machine, from the repository root: `. benchmarks/gpu/setup_site.sh`.
# Installs the carried wheels (.whl/ -> /tmp/site, and .gpu6/whl/ -> /tmp/site6 when carried), makes
# gsplat load .gpu/gsplat_cuda.so when carried and it renders (else gsplat JIT-builds into /tmp/ext on first use:
# ~4 min; `gsplat_build_to DIR` builds it now and copies the .so there), unpacks the bundled
# submap .gpu/bench/$SUBMAP (default submap_010) as the one-submap world /tmp/world (benchmarks/gpu/bundle.py), and
# exports PYTHONPATH. Re-sourcing on a warm machine skips what is already there. See
# docs/benchmarks.md, "Running the GPU benchmarks".
export PYTHONUNBUFFERED=1 TORCH_EXTENSIONS_DIR=/tmp/ext
. benchmarks/gpu/functions.sh
_pip() { python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$1" "${@:2}"; }
if [ ! -d /tmp/site/gsplat ]; then
  _pip /tmp/site "${WHEELS:-.whl}"/*.whl || return 1  # WHEELS: another wheel folder (e.g. a slimmer set)
fi
if [ -d .gpu6/whl ] && [ ! -e /tmp/site6/.done ]; then
  _pip /tmp/site6 .gpu6/whl/*.whl && touch /tmp/site6/.done || return 1
fi
export PYTHONPATH=/tmp/site6:/tmp/site:$PWD
# The plugin is on PYTHONPATH, not installed, so nerfstudio's entry points cannot find it: name it
# for eval_setup (reloc-6dgs, reloc-recon); train_timing registers it itself.
export NERFSTUDIO_METHOD_CONFIGS="regsplatfacto=regsplatfacto.method_configs:regsplatfacto"
export NERFSTUDIO_DATAPARSER_CONFIGS="metric-submap=regsplatfacto.dataparser_spec:metric_submap"
if [ -f .gpu/gsplat_cuda.so ]; then
  python3 benchmarks/gpu/prebuilt_gsplat.py use /tmp/site .gpu/gsplat_cuda.so || return 1  # else the JIT build
fi
if [ -d ".gpu/bench/$SUBMAP" ]; then
  unpack_world ".gpu/bench/$SUBMAP" /tmp/world "$SUBMAP" || return 1
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
[ -f .gpu/commit.txt ] && echo "code: $(cat .gpu/commit.txt)"
