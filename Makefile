# Two commands do everything on a fresh machine: `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.setup-done
export TORCH_COMPILE_DISABLE := 1

.PHONY: demo test setup

$(STAMP): pyproject.toml scripts/setup_env.sh
	VENV=$(VENV) scripts/setup_env.sh
	touch $@

setup: $(STAMP)

DEMO_OUT ?= outputs/demo

# The main job, the most complete pipeline that exists so far: the `small` benchmark world
# (reused when it is already there), loaded through nerfstudio, and a rasterizer speed check.
demo: $(STAMP)
	@test -f $(DEMO_OUT)/world/manifest.json || $(VENV)/bin/reloc-synth small --out $(DEMO_OUT)/world
	$(VENV)/bin/reloc-validate $(DEMO_OUT)/world
	$(PY) -m benchmarks.raster_cpu_speed --repeats 5

# pytest exits 5 when it collects nothing: that is a broken suite, not a pass.
test: $(STAMP)
	@$(PY) -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: treating as failure"; exit 1; fi; exit $$rc
