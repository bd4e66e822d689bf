# Two commands on a fresh clone: `make demo` and `make test`. Each sets up the .venv it needs.
PYTHON ?= python3.11
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RUN    ?= runs/demo
PYTEST_ARGS ?=

.PHONY: setup demo test test-fast bench lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "need $(PYTHON) (bpy 4.5 wheels exist for Python 3.11 only)"; exit 2; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -e ".[train,ray,dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/anymate-data run $(RUN) --config pipelines/demo.toml

test: $(STAMP)
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# The tests that need neither Blender nor Ray nor torch.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -m "not blender and not ray and not torch" $(PYTEST_ARGS)

bench: $(STAMP)
	$(BIN)/python -m benchmarks.run

lint: $(STAMP)
	$(BIN)/ruff check anymate_data tests benchmarks

clean:
	rm -rf $(VENV) runs .pytest_cache
