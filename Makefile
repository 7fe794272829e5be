# priorbake: install, test, bake the benchmark scenes.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# The torch extra's tests need a CPU build; on this project's machines torch==2.13.0 is one.
TORCH_SPEC ?= torch==2.13.0
WITH_TORCH ?= 1
# Scaling out's extras (Ray, submitit, s3fs + moto) add about 75 s and 400 MB to an install.
EXTRAS ?= dev,ray,slurm,test-s3
PRIORBAKE ?= $(BIN)/priorbake
CACHE_DIR ?= cache
DATA_ROOT ?= data
MODEL ?= vggt
RUN_ARGS ?=

# The benchmark splits; tests/test_makefile.py checks them against priorbake.scene.datasets.
DTU_SCENES := $(addprefix dtu/scan,24 37 40 55 63 65 69 83 97 105 106 110 114 118 122)
TNT_SCENES := $(addprefix tnt/,Barn Caterpillar Courthouse Ignatius Meetingroom Truck)
SHINY_SCENES := $(addprefix shiny_blender/,car coffee helmet toaster)

.PHONY: install test test-fast lint demo bench faults priors dtu tnt shiny feed-cmgs conformance clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	if [ "$(WITH_TORCH)" = "1" ]; then $(BIN)/pip install --quiet "$(TORCH_SPEC)"; fi
	$(BIN)/pip install --quiet -e ".[$(EXTRAS)$(if $(filter 1,$(WITH_TORCH)),$(comma)torch)]"
	touch $@

comma := ,

test: install
	$(BIN)/python -m pytest -q -n 2

test-fast: install
	$(BIN)/python -m pytest -q -x

lint: install
	$(BIN)/ruff check priorbake tests bench
	$(BIN)/ruff format --check priorbake tests bench
	$(BIN)/mypy

demo: install
	$(PRIORBAKE) demo --out demo-out

bench: install
	for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

# Fault harness (not part of make test): kills, races, crashes at every step, chunk
# damage, bad inputs. make faults FAULT_ARGS="--kills 5 --pairs 8" for a shorter run.
FAULT_ARGS ?=
faults: install
	$(BIN)/python bench/faults.py $(FAULT_ARGS)

# make priors MODEL=vggt SCENES="dtu/scan24 dtu/scan37" [RUN_ARGS="--max-frames 16"]
# A scene whose prior is complete in the cache is skipped; scenes run in parallel under make -j.
SCENES ?=
PRIOR_NAME ?= $(MODEL)
PRIOR_TARGETS := $(addprefix prior-,$(subst /,__,$(SCENES)))
.PHONY: $(PRIOR_TARGETS)
priors: $(PRIOR_TARGETS)

$(PRIOR_TARGETS): prior-%: | install
	@if $(PRIORBAKE) status $(CACHE_DIR)/$(subst __,/,$*).zarr --prior $(PRIOR_NAME) >/dev/null 2>&1; then \
		echo "$(subst __,/,$*): $(PRIOR_NAME) complete, skipped"; \
	else \
		$(PRIORBAKE) run --model $(MODEL) --scene $(subst __,/,$*) --data-root $(DATA_ROOT) --cache-dir $(CACHE_DIR) --name $(PRIOR_NAME) $(RUN_ARGS); \
	fi

dtu:
	$(MAKE) priors SCENES="$(DTU_SCENES)"

tnt:
	$(MAKE) priors SCENES="$(TNT_SCENES)"

shiny:
	$(MAKE) priors SCENES="$(SHINY_SCENES)" RUN_ARGS="--split train $(RUN_ARGS)"

# make feed-cmgs SCENE=dtu/scan24 [MODEL=vggt]: priors, then the CMGS trainer's layout beside the images.
feed-cmgs:
	$(MAKE) priors SCENES="$(SCENE)"
	$(PRIORBAKE) export $(CACHE_DIR)/$(SCENE).zarr --prior $(PRIOR_NAME) --format cmgs

# make conformance: nerfstudio's own dataparser and depth loader on a nerfstudio export, in a
# venv of its own that reuses this venv's packages (torch included) through a .pth file, so
# nothing CUDA is pulled: nerfstudio and the few modules its dataparser imports, --no-deps.
# Skipped, with the reason, when they cannot be installed (no network, no wheel).
CONFORMANCE_VENV ?= .venv-conformance
NERFSTUDIO_SPEC ?= nerfstudio==1.1.5
NERFSTUDIO_IMPORT_DEPS ?= jaxtyping viser msgspec websockets zstandard tensorboard absl-py
# For load_3D_points (splatfacto's default); best effort: it needs the system's libusb.
OPEN3D_SPEC ?= open3d-cpu==0.20.0
conformance: install
	@set -e; \
	if [ ! -x $(CONFORMANCE_VENV)/bin/python ]; then $(BIN)/python -m venv $(CONFORMANCE_VENV); fi; \
	$(BIN)/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])" \
		> "$$($(CONFORMANCE_VENV)/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")/_priorbake_shared.pth"; \
	if ! $(CONFORMANCE_VENV)/bin/python -c "import nerfstudio.data.dataparsers.nerfstudio_dataparser" >/dev/null 2>&1; then \
		if ! log=$$($(CONFORMANCE_VENV)/bin/pip install --quiet --no-deps "$(NERFSTUDIO_SPEC)" $(NERFSTUDIO_IMPORT_DEPS) 2>&1); then \
			echo "conformance: skipped (cannot install $(NERFSTUDIO_SPEC): $$(echo "$$log" | grep -v WARNING | tail -1))"; exit 0; \
		fi; \
		if ! err=$$($(CONFORMANCE_VENV)/bin/python -c "import nerfstudio.data.dataparsers.nerfstudio_dataparser" 2>&1); then \
			echo "conformance: skipped (nerfstudio's dataparser does not import: $$(echo "$$err" | tail -1))"; exit 0; \
		fi; \
	fi; \
	$(CONFORMANCE_VENV)/bin/python -c "import open3d" >/dev/null 2>&1 || \
		$(CONFORMANCE_VENV)/bin/pip install --quiet --no-deps "$(OPEN3D_SPEC)" >/dev/null 2>&1 || true; \
	PYTHONPATH=$(CURDIR) $(CONFORMANCE_VENV)/bin/python tests/export/conformance/nerfstudio_dataparser.py

clean:
	rm -rf demo-out .pytest_cache
