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
DEMO_STEPS ?= 300
DEMO_SUBMAP ?= submap_001
DEMO_METHODS ?= regsplatfacto-photo regsplatfacto-chamfer-lidar regsplatfacto
# A CPU-sized schedule: full resolution, refinement and the Chamfer ramp scaled to DEMO_STEPS.
DEMO_TRAIN_ARGS = --vis tensorboard --max-num-iterations $(DEMO_STEPS) --steps-per-eval-image 0 \
	--steps-per-eval-all-images 0 --steps-per-eval-batch 0 --pipeline.model.num-downscales 0 \
	--pipeline.model.warmup-length 60 --pipeline.model.refine-every 30 --pipeline.model.sh-degree-interval 60 \
	--pipeline.model.chamfer-start 30 --pipeline.model.chamfer-end 120 --pipeline.model.num-random 20000

# The main job, the most complete pipeline that exists so far: the `small` benchmark world,
# validated through nerfstudio's dataparser; plane-sweep MVS priors for the trained submap; the
# photometric baseline, the LiDAR-supervised variant and the full method trained on it on the CPU,
# with their Table I metrics; the keyframe index and retrieval of the world's queries, with
# recall@1/@5. Reuses what exists.
demo: $(STAMP)
	@test -f $(DEMO_OUT)/world/manifest.json || $(VENV)/bin/reloc-synth small --out $(DEMO_OUT)/world
	$(VENV)/bin/reloc-validate $(DEMO_OUT)/world
	$(VENV)/bin/reloc-mvs --map $(DEMO_OUT)/world --submaps $(DEMO_SUBMAP) --out $(DEMO_OUT)/mvs.json
	@for m in $(DEMO_METHODS); do \
	  ls $(DEMO_OUT)/runs/$(DEMO_SUBMAP)/$$m/*/nerfstudio_models/*.ckpt >/dev/null 2>&1 || \
	  $(VENV)/bin/ns-train $$m --output-dir $(DEMO_OUT)/runs $(DEMO_TRAIN_ARGS) \
	    metric-submap --data $(DEMO_OUT)/world/$(DEMO_SUBMAP) || exit 1; \
	done
	$(VENV)/bin/reloc-recon --checkpoints $(DEMO_OUT)/runs/$(DEMO_SUBMAP)/*/*/config.yml --out $(DEMO_OUT)/recon.json
	@test -f $(DEMO_OUT)/world/retrieval/effnet_gem/index.faiss || $(VENV)/bin/reloc-index --map $(DEMO_OUT)/world
	$(VENV)/bin/reloc-retrieve --map $(DEMO_OUT)/world --queries $(DEMO_OUT)/world/queries.json --out $(DEMO_OUT)/retrieval.json

# pytest exits 5 when it collects nothing: that is a broken suite, not a pass.
test: $(STAMP)
	@$(PY) -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: treating as failure"; exit 1; fi; exit $$rc
