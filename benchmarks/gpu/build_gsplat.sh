#!/usr/bin/env bash
# Build gsplat 1.4.0's CUDA extension ahead of time, on any x86-64 Linux machine with nvcc (no GPU
# needed), so that the GPU machine loads it instead of JIT-building it on first use:
#   bash benchmarks/gpu/build_gsplat.sh GSPLAT_WHEEL OUT.so
# wheelhouse.sh runs it with GSPLAT_SO=1. The build matches the GPU machine: Python 3.12 ($PYTHON312,
# default python3.12 on PATH or pyenv's 3.12), torch $TORCH_VERSION (default 2.11.0, PyPI's build of
# which is CUDA 13.0) in a venv under $BUILD_DIR (default /tmp/gsplat_build; ~4 GB of downloads),
# nvcc from $CUDA_HOME (default /usr/local/cuda; CUDA 13.0), and the flags torch's JIT uses for
# $TORCH_CUDA_ARCH_LIST (default "9.0+PTX": sm_90, H100 and H200). On the GPU machine install.sh makes
# gsplat load the result after rendering a few Gaussians with it (prebuilt_gsplat.py use).
set -euo pipefail
wheel=${1:?usage: bash benchmarks/gpu/build_gsplat.sh GSPLAT_WHEEL OUT.so}
out=$(realpath -m "${2:?usage: bash benchmarks/gpu/build_gsplat.sh GSPLAT_WHEEL OUT.so}")
work=${BUILD_DIR:-/tmp/gsplat_build}
cuda=${CUDA_HOME:-/usr/local/cuda}
py=${PYTHON312:-$(command -v python3.12 || ls -d "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.12.*/bin/python 2>/dev/null | tail -1 || true)}
[ -n "$py" ] || { echo "no Python 3.12 found: set PYTHON312" >&2; exit 1; }
[ -f "$wheel" ] || { echo "no gsplat wheel $wheel: run benchmarks/gpu/wheelhouse.sh first" >&2; exit 1; }
[ -x "$cuda/bin/nvcc" ] || { echo "no nvcc at $cuda/bin/nvcc: set CUDA_HOME (CUDA 13.0)" >&2; exit 1; }
[ -x "$work/venv/bin/python" ] || "$py" -m venv "$work/venv"
"$work/venv/bin/pip" install -q "torch==${TORCH_VERSION:-2.11.0}" ninja numpy "$wheel"
rm -rf "$work/ext"
CUDA_HOME=$cuda TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0+PTX} MAX_JOBS=$(nproc) TORCH_EXTENSIONS_DIR="$work/ext" \
  "$work/venv/bin/python" benchmarks/gpu/prebuilt_gsplat.py build "$out"
