# One command each on a fresh machine: `make demo`, `make test`.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DEMO    ?= demo_out

.PHONY: setup test test-fast test-slow demo bench docs clean

setup: $(STAMP)

# Idempotent: the venv and the editable install are redone only when pyproject.toml changes.
$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null || { echo "make setup: $(PY) not found (Python 3.11 is required)"; exit 1; }
	bash tools/install-system-packages.sh
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev,ray]'
	@# exactly one OpenCV distribution (an older setup may have the headless one beside opencv-python)
	if $(BIN)/python -m pip show -q opencv-python-headless 2>/dev/null; then \
	  $(BIN)/python -m pip uninstall -y -q opencv-python-headless && \
	  $(BIN)/python -m pip install -q --force-reinstall --no-deps 'opencv-python>=4.10,<4.12'; fi
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check dpr_data dpr_models pipelines tests tools
	@# -n auto: one pytest worker per core, each test file whole on one (tests/conftest.py groups them)
	$(BIN)/python -m pytest -q -rs --durations=15 -n auto --dist loadgroup   # -rs: say why anything was skipped

# The edit loop: no simulator, no Ray, no S3 server, no whole pipeline (tests/conftest.py puts each test in its tiers)
test-fast: $(STAMP)
	$(BIN)/ruff check dpr_data dpr_models pipelines tests tools
	DPR_TEST_TIER=fast $(BIN)/python -m pytest -q -rs --durations=10 -n auto --dist loadgroup \
	  -m 'not slow and not sim and not render and not ray and not s3 and not e2e'

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

# The main job on the built-in sample, end to end: a ScanNet-layout source -> shards (verified, previewed) ->
# DPR pretraining (a few steps) -> PickCube demos by the shipped DAPG expert (experts/PickCube-v1) -> BC (scratch
# and DPR encoders) -> online evaluation -> results table and plot -> Grad-CAM of the encoder -> the sample datasets' cards.
demo: $(STAMP)
	rm -rf $(DEMO)
	$(BIN)/dpr-data make-sample $(DEMO)/source
	$(BIN)/dpr-data build-scannet $(DEMO)/source $(DEMO)/scannet
	$(BIN)/dpr-data verify $(DEMO)/scannet
	$(BIN)/dpr-data inspect $(DEMO)/scannet --preview $(DEMO)/preview.png
	$(BIN)/python pipelines/recipes/paper_table.py --preset demo --out $(DEMO) --scannet $(DEMO)/scannet
	$(BIN)/dpr-train gradcam --encoder $(DEMO)/pretrain/dpr --data $(DEMO)/scannet --out $(DEMO)/gradcam \
	  --num-frames 4 --resolution 128
	$(BIN)/python pipelines/recipes/sample_cards.py --work $(DEMO)
	@echo "demo: results in $(DEMO)/table.md, $(DEMO)/plots/, $(DEMO)/bc/*/*/videos/, $(DEMO)/gradcam/, data_cards/"

# The docs site (mkdocs.yml): strict, so a broken link, anchor or snippet fails; `make test` builds it too
# (tests/test_docs.py). `$(BIN)/mkdocs serve` serves it at http://127.0.0.1:8000 with live reload.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

bench: $(STAMP)
	$(BIN)/python pipelines/benchmarks/bench_build_scannet.py

clean:
	rm -rf $(DEMO) .pytest_cache
