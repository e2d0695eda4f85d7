# postcal: `make demo` runs the main job on the sample blocks, `make test` runs the tests.
# Both create the virtual environment .venv and install postcal into it when needed.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed-stamp
DEMO   ?= demo-out

.PHONY: install test demo demo-loop bench accuracy lint samples clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv --system-site-packages $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/postcal solve samples/strip/block.csv --config samples/strip/postcal.yaml
	mkdir -p $(DEMO)
	$(BIN)/postcal solve samples/block/block.csv --config samples/block/postcal.yaml \
	    -o $(DEMO)/corrected.csv --report $(DEMO)/report.json --force
	@echo "corrected coordinates: $(DEMO)/corrected.csv, report: $(DEMO)/report.json"
	$(MAKE) --no-print-directory demo-loop
	$(BIN)/postcal report $(DEMO)/report.json --out $(DEMO)/figures
	@echo "report of samples/block: $(DEMO)/figures/report.html"

# The whole loop on a block simulated from photos: simulate, adjust, solve (direct and rigorous),
# correct, re-adjust; then a before/after table of sigma0 and check-point RMSE.
LOOP = $(DEMO)/loop
demo-loop: $(STAMP)
	mkdir -p $(LOOP)
	$(BIN)/postcal simulate --config samples/photo/sim.yaml --out $(LOOP)/sim --force -q
	$(BIN)/postcal simulate --config samples/photo/sim.yaml --out $(LOOP)/reference --force -q \
	    --without-systematic-errors > /dev/null
	$(BIN)/postcal adjust $(LOOP)/sim/block.csv --control $(LOOP)/sim/control.csv \
	    --config $(LOOP)/sim/postcal.yaml --report $(LOOP)/adjust-input.json --force -q > /dev/null
	$(BIN)/postcal adjust $(LOOP)/reference/block.csv --control $(LOOP)/reference/control.csv \
	    --config $(LOOP)/reference/postcal.yaml --report $(LOOP)/adjust-reference.json --force -q > /dev/null
	for m in direct rigorous; do \
	  $(BIN)/postcal solve $(LOOP)/sim/block.csv --config $(LOOP)/sim/postcal.yaml --method $$m \
	      $$( [ $$m = rigorous ] && echo --control $(LOOP)/sim/control.csv ) \
	      -o $(LOOP)/corrected-$$m.csv --report $(LOOP)/solve-$$m.json --force -q > /dev/null && \
	  $(BIN)/postcal adjust $(LOOP)/corrected-$$m.csv --control $(LOOP)/sim/control.csv \
	      --config $(LOOP)/sim/postcal.yaml -o $(LOOP)/readjusted-$$m.csv \
	      --report $(LOOP)/adjust-$$m.json --force -q > /dev/null || exit 1; \
	done
	$(BIN)/python samples/loop_table.py $(LOOP)
	@echo "loop outputs in $(LOOP)/ (solve-rigorous.json holds the rigorous parameters)"

bench: $(STAMP)
	$(BIN)/python bench/bench_solve.py
	$(BIN)/python bench/bench_adjust.py
	$(BIN)/python bench/bench_batch.py

# what limits the rigorous method on photo-simulated blocks (figures quoted in docs/validation.md)
accuracy: $(STAMP)
	$(BIN)/python bench/rigorous_accuracy.py

lint: $(STAMP)
	$(BIN)/ruff check postcal tests bench samples docs
	$(BIN)/mypy --strict postcal

samples: $(STAMP)
	$(BIN)/python samples/make_samples.py

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache
