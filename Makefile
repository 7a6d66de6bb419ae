# Two entry points; each makes its own virtual environment and installs everything.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install demo test lint clean

$(BIN)/fastdp: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# CPU torch first (on this machine it is a local file); the range in pyproject then adds nothing.
	$(BIN)/pip install -q torch==2.13.0
	# viz, tracking and ray: their tests run in CI (viz + tracking about 35 s and 300 MB of wheels
	# more to install; ray: the bench's Ray backend against a local instance)
	$(BIN)/pip install -q -e '.[dev,adroit,viz,tracking,ray]'
	touch $(BIN)/fastdp

install: $(BIN)/fastdp

# The whole chain on a built-in default: an easy Meta-World task, a CPU-sized training budget.
DEMO_TASK ?= metaworld/drawer-close
DEMO_DIR ?= demo_out
DEMO_MINUTES ?= 8
DEMO_EPOCHS ?= 14
# 14 epochs of 63 batches take ~4 minutes here; the cosine schedule is planned over them, and
# --max-minutes caps a slower machine.
demo: install
	$(BIN)/fastdp collect $(DEMO_TASK) --episodes 10 --out $(DEMO_DIR)/data.zarr --overwrite
	$(BIN)/fastdp data info $(DEMO_DIR)/data.zarr
	$(BIN)/fastdp train $(DEMO_DIR)/data.zarr --out $(DEMO_DIR)/run --overwrite --batch-size 32 \
		--epochs $(DEMO_EPOCHS) --max-minutes $(DEMO_MINUTES) --checkpoint-every 7
	$(BIN)/fastdp eval $(DEMO_DIR)/run --episodes 20 --workers 2

test: install
	$(BIN)/python -m pytest tests

lint: install
	$(BIN)/ruff check fastdp tests benchmarks
	$(BIN)/ruff format --check fastdp tests benchmarks

clean:
	rm -rf $(VENV) demo_out
