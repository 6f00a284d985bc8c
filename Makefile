# Two commands do everything on a fresh machine: `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.setup-done
export TORCH_COMPILE_DISABLE := 1

.PHONY: demo test setup lint

$(STAMP): pyproject.toml scripts/setup_env.sh
	VENV=$(VENV) scripts/setup_env.sh
	touch $@

setup: $(STAMP)

DEMO_OUT ?= outputs/demo
DEMO_ARGS ?=

# The main job: `reloc-demo` generates the `small` world, computes MVS priors, trains the
# photometric baseline and the full method on two submaps on the CPU, indexes and retrieves, and
# evaluates the pose methods (reloc/cli/demo.py), with the `cpu` profile (reloc/presets.py;
# DEMO_ARGS="--profile paper" for the paper's). Reuses what exists under DEMO_OUT. It is the
# suite's end-to-end benchmark, not a test (~14 min idle on 2 cores): `python -m benchmarks.demo`
# also compares a run with an earlier one.
demo: $(STAMP)
	$(VENV)/bin/reloc-demo --out $(DEMO_OUT) $(DEMO_ARGS)

# ruff, pinned in the dev extra: formatting and lint rules as configured in pyproject.toml.
lint: $(STAMP)
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .

# pytest exits 5 when it collects nothing: that is a broken suite, not a pass.
test: $(STAMP)
	@$(PY) -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: treating as failure"; exit 1; fi; exit $$rc
