# Build gsplat's CUDA extension for the device machine on this CPU machine, so that no device call
# spends its ~195 s on gsplat's JIT build: `bash benchmarks/gpu/build_gsplat_here.sh [OUT.so]`
# (default .gpu/gsplat_cuda.so; 26 min on 2 cores, ~4 GB of downloads into /tmp/gsplat_build included).
#
# The device runs Python 3.12, torch 2.11.0+cu130 and nvcc 13.0 on sm_90 cards (H100, H200); this
# builds with the same: pyenv's Python 3.12, PyPI's torch 2.11.0 (a cu130 build), this machine's
# nvcc 13.0 (/usr/local/cuda) and the flags torch's JIT uses there (`-gencode` compute_90 and sm_90,
# as TORCH_CUDA_ARCH_LIST="9.0+PTX" gives). No GPU is needed to compile. setup_site.sh makes gsplat
# load the result (benchmarks/gpu/prebuilt_gsplat.py, which also builds it here).
set -euo pipefail
out=$(realpath -m "${1:-.gpu/gsplat_cuda.so}")
work=/tmp/gsplat_build
py=$(ls -d /root/.pyenv/versions/3.12.*/bin/python 2>/dev/null | tail -1 || true)
[ -n "$py" ] || py=$(command -v python3.12 || true)
[ -n "$py" ] || { echo "no Python 3.12 found (looked in /root/.pyenv/versions/3.12.* and PATH)" >&2; exit 1; }
[ -x /usr/local/cuda/bin/nvcc ] || { echo "no nvcc at /usr/local/cuda/bin/nvcc (CUDA 13.0 is needed)" >&2; exit 1; }
wheel=$(ls .whl/gsplat-1.4.0-*.whl 2>/dev/null || true)
[ -n "$wheel" ] || { echo "no .whl/gsplat-1.4.0-*.whl: run ../shared/tools/offline-gpu-wheels.sh .whl first" >&2; exit 1; }
[ -x "$work/venv/bin/python" ] || "$py" -m venv "$work/venv"
"$work/venv/bin/pip" install -q torch==2.11.0 ninja numpy "$wheel"
rm -rf "$work/ext"
CUDA_HOME=/usr/local/cuda TORCH_CUDA_ARCH_LIST="9.0+PTX" MAX_JOBS=$(nproc) TORCH_EXTENSIONS_DIR="$work/ext" \
  "$work/venv/bin/python" benchmarks/gpu/prebuilt_gsplat.py build "$out"
