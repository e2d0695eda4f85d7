# postcal: `make demo` runs the main job on the sample blocks, `make test` runs the tests.
# Both create the virtual environment .venv and install postcal into it when needed.
PYTHON ?= python3
VENV   ?= .venv
BIN     = $(VENV)/bin
STAMP   = $(VENV)/.installed-stamp
DEMO   ?= demo-out

.PHONY: install test demo bench lint samples clean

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

bench: $(STAMP)
	$(BIN)/python bench/bench_solve.py

lint: $(STAMP)
	$(BIN)/ruff check postcal tests bench samples

samples: $(STAMP)
	$(BIN)/python samples/make_samples.py

clean:
	rm -rf $(VENV) $(DEMO) .pytest_cache
