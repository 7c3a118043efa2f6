# omni-dsc: two commands do all set-up — `make demo` and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test test-vcan lint bench bench-loop clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml firmware_py/_kernels.c drivers/_codec.c
	$(BIN)/python -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/omr hil --out out/demo

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# the kernel-vcan tests alone (needs vcan0: `modprobe vcan` or ../shared/tools/vcan-uml/vcan-uml-run)
test-vcan: $(STAMP)
	$(BIN)/python -m pytest -q -m vcan

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python tools/bench_step.py
	$(BIN)/python tools/bench_codec.py
	$(BIN)/python tools/bench_sim.py

# the real-time budget, before (e53f85d) and after, with the machine's floor, and the realtime outcomes (≈ 16 min)
bench-loop: $(STAMP)
	$(BIN)/python tools/bench_loop.py --outcomes

clean:
	rm -rf $(VENV) out .pytest_cache
