# postcal: `make demo` runs the main job on the sample blocks, `make test` runs the tests.
# Both create the virtual environment .venv (without the system's packages) and install postcal
# into it when needed: demo the runtime dependencies and matplotlib, test the dev set.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
DEMO   ?= demo-out
PIP     = $(BIN)/python -m pip install --quiet --disable-pip-version-check
# Two installs into one virtual environment that does NOT see the system's packages, so that
# what the targets run proves the declared dependencies suffice:
#   RUN: postcal's runtime dependencies + matplotlib (extra `plot`) + CHOLMOD (extra `cholmod`, a
#        binary wheel that bundles its BLAS; without one the SuperLU fallback): demo, samples, bench
#   DEV: the extra `dev` (tests, ruff, dask; includes plot): test, lint
RUN = $(VENV)/.installed-plot
DEV = $(VENV)/.installed-dev

.PHONY: install test test-slow demo demo-loop bench bench-full bench-factor bench-subblocks bench-batch accuracy lint samples clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(RUN): pyproject.toml | $(BIN)/python
	@if grep -qi 'include-system-site-packages *= *true' $(VENV)/pyvenv.cfg; then \
	  echo "$(VENV) sees the system's packages (not made by this Makefile): 'make clean' first"; \
	  exit 2; fi
	$(PIP) --only-binary cvxopt -e '.[plot,cholmod]' || { \
	  echo "note: the extra 'cholmod' (cvxopt: CHOLMOD with its own BLAS, a binary wheel) could not be"; \
	  echo "      installed here: postcal factorises wide model systems with SuperLU instead (slower;"; \
	  echo "      README, section CHOLMOD)"; \
	  $(PIP) -e '.[plot]'; }
	touch $@

$(DEV): $(RUN)
	$(PIP) -e '.[dev]'
	touch $@

install: $(RUN)

test: $(DEV)
	$(BIN)/python -m pytest -q -m 'not slow'

# the slow acceptance tests (fuzz, determinism across threads and processes, ...); CI runs both
test-slow: $(DEV)
	$(BIN)/python -m pytest -q -m slow

demo: $(RUN)
	$(BIN)/postcal solve samples/strip/block.csv --config samples/strip/postcal.yaml
	mkdir -p $(DEMO)
	$(BIN)/postcal solve samples/block/block.csv --config samples/block/postcal.yaml \
	    -o $(DEMO)/corrected.csv --report $(DEMO)/report.json --force
	@echo "corrected coordinates: $(DEMO)/corrected.csv, report: $(DEMO)/report.json"
	$(MAKE) --no-print-directory demo-loop
	$(BIN)/postcal -q report $(DEMO)/report.json --out $(DEMO)/figures --force
	@echo "report of samples/block: $(DEMO)/figures/report.html"

# The whole loop on a block simulated from photos: simulate, adjust, solve (direct and rigorous),
# correct, re-adjust; then a before/after table of sigma0 and check-point RMSE.
LOOP = $(DEMO)/loop
demo-loop: $(RUN)
	mkdir -p $(LOOP)
	$(BIN)/postcal -q simulate --config samples/photo/sim.yaml --out $(LOOP)/sim --force
	$(BIN)/postcal -q simulate --config samples/photo/sim.yaml --out $(LOOP)/reference --force \
	    --without-systematic-errors
	$(BIN)/postcal -q adjust $(LOOP)/sim/block.csv --control $(LOOP)/sim/control.csv \
	    --config $(LOOP)/sim/postcal.yaml --report $(LOOP)/adjust-input.json --force
	$(BIN)/postcal -q adjust $(LOOP)/reference/block.csv --control $(LOOP)/reference/control.csv \
	    --config $(LOOP)/reference/postcal.yaml --report $(LOOP)/adjust-reference.json --force
	for m in direct rigorous; do \
	  $(BIN)/postcal -q solve $(LOOP)/sim/block.csv --config $(LOOP)/sim/postcal.yaml --method $$m \
	      $$( [ $$m = rigorous ] && echo --control $(LOOP)/sim/control.csv ) \
	      -o $(LOOP)/corrected-$$m.csv --report $(LOOP)/solve-$$m.json --force && \
	  $(BIN)/postcal -q adjust $(LOOP)/corrected-$$m.csv --control $(LOOP)/sim/control.csv \
	      --config $(LOOP)/sim/postcal.yaml -o $(LOOP)/readjusted-$$m.csv \
	      --report $(LOOP)/adjust-$$m.json --force || exit 1; \
	done
	$(BIN)/python samples/loop_table.py $(LOOP)
	@echo "loop outputs in $(LOOP)/ (solve-rigorous.json holds the rigorous parameters)"

# the speed table of docs/validation.md section 7: --quick under 10 minutes; bench-full adds the
# 1,000,000-model direct and 100,000-model rigorous blocks (about an hour)
bench: $(RUN)
	$(BIN)/python bench/run.py --quick

bench-full: $(RUN)
	$(BIN)/python bench/run.py --full

# the factorisation candidates of postcal.linalg.sparse on the real reduced model system
bench-factor: $(RUN)
	$(BIN)/python bench/bench_factor.py

# the sub-block factorisation on the real model systems of 100,000 models (1000 x 100 and
# 100 x 1000; making the two blocks takes about an hour, docs/validation.md section 7)
bench-subblocks: $(RUN)
	$(BIN)/python bench/bench_subblocks.py --inverse

bench-batch: $(RUN)
	$(BIN)/python bench/bench_batch.py

# what limits the rigorous method on photo-simulated blocks (figures quoted in docs/validation.md)
accuracy: $(RUN)
	$(BIN)/python bench/rigorous_accuracy.py

lint: $(DEV)
	$(BIN)/ruff check postcal tests bench samples docs
	$(BIN)/mypy --strict postcal

samples: $(RUN)
	$(BIN)/python samples/make_samples.py

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache
