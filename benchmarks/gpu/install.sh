# Install a wheelhouse on the offline GPU machine; source it from the repository root:
#   WHEELHOUSE=/path/to/wheelhouse . benchmarks/gpu/install.sh
# (run.sh does this itself). It installs $WHEELHOUSE/wheels into $WORK/site with
#   pip install --no-index --no-deps --find-links $WHEELHOUSE/wheels -r $WHEELHOUSE/requirements.txt
# makes gsplat load $WHEELHOUSE/gsplat_cuda.so when there and it renders (else gsplat JIT-builds its
# extension into $WORK/ext on first use), unpacks the bundle $WHEELHOUSE/bundles/$SUBMAP as the
# one-submap world $WORK/world, and exports PYTHONPATH. Sourcing it again skips what is done; another
# wheelhouse (other requirements, e.g. one made with wheelhouse.sh's ONLY) adds its packages to the
# same site, so the packages can be split over several wheelhouses.
# SKIP_INSTALL=1 uses the current Python environment as it is (no pip, no prebuilt .so) and only
# unpacks the bundle: a dry run on a machine with the project's environment.
# See benchmarks/gpu/README.md.
. benchmarks/gpu/functions.sh
export PYTHONUNBUFFERED=1 TORCH_EXTENSIONS_DIR=$WORK/ext
if [ "${SKIP_INSTALL:-0}" = 1 ]; then  # the current Python environment has everything (a dry run)
  export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
else
  if [ -z "${WHEELHOUSE:-}" ] || [ ! -f "$WHEELHOUSE/requirements.txt" ]; then
    echo "WHEELHOUSE=${WHEELHOUSE:-} holds no requirements.txt: build one with benchmarks/gpu/wheelhouse.sh" >&2
    return 1
  fi
  marker=$WORK/site/.installed-$(sha1sum < "$WHEELHOUSE/requirements.txt" | cut -c1-12)
  if [ ! -e "$marker" ]; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$WORK/site" \
      --find-links "$WHEELHOUSE/wheels" -r "$WHEELHOUSE/requirements.txt" || return 1
    touch "$marker"
  fi
  export PYTHONPATH=$WORK/site:$PWD
  # The plugin is on PYTHONPATH, not installed, so nerfstudio's entry points cannot find it: name its
  # methods and dataparser (pyproject.toml's entry points) for ns-train, eval_setup and reloc-train.
  entry_points() { "$PY" -c 'import sys, tomllib
e = tomllib.load(open("pyproject.toml", "rb"))["project"]["entry-points"][sys.argv[1]]
print(",".join(f"{k}={v}" for k, v in e.items()))' "$1"; }
  NERFSTUDIO_METHOD_CONFIGS=$(entry_points nerfstudio.method_configs) || return 1
  NERFSTUDIO_DATAPARSER_CONFIGS=$(entry_points nerfstudio.dataparser_configs) || return 1
  export NERFSTUDIO_METHOD_CONFIGS NERFSTUDIO_DATAPARSER_CONFIGS
  if [ -f "$WHEELHOUSE/gsplat_cuda.so" ]; then
    "$PY" benchmarks/gpu/prebuilt_gsplat.py use "$WORK/site" "$WHEELHOUSE/gsplat_cuda.so" || return 1
  fi
fi
if [ -n "${WHEELHOUSE:-}" ] && [ -d "$WHEELHOUSE/bundles/$SUBMAP" ]; then
  unpack_world "$WHEELHOUSE/bundles/$SUBMAP" "$WORK/world" "$SUBMAP" || return 1
fi
