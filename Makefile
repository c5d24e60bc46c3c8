# robotd: the two commands a new user runs are `make run` and `make test`.
# Each sets up .venv on first use (Python >= 3.11 needed), then runs.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.robotd-installed
# Foxglove's own TypeScript libraries, which tests/test_interop.py runs against robotd.
NODE_STAMP := tests/node/node_modules/.robotd-installed

.PHONY: run test soak lint check bench install clean

# The C source too: an editable install builds services/mapping/_bilinear.c in place, once.
$(STAMP): pyproject.toml services/mapping/_bilinear.c
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "robotd needs Python >= 3.11, found " + sys.version.split()[0])'
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

# The simulated robot in the simulated room: three stations, a person walking by, outputs
# in ./robotd-out/room-<time>/ (about a minute).
run: $(STAMP)
	$(BIN)/robotd sim --no-stream

$(NODE_STAMP): tests/node/package-lock.json
	@if command -v npm >/dev/null 2>&1; then \
		npm ci --prefix tests/node --no-audit --no-fund --loglevel=error && touch $@; \
	else echo "npm not found: tests/test_interop.py will skip (it fails under CI)"; fi

test: $(STAMP) $(NODE_STAMP) lint
	$(BIN)/python -m pytest

# The full-length runs behind the short forms in `make test` (Toda's hour in the room, 100
# stalled viewers for 5 minutes). `python bench/soak.py` measures memory over hours.
soak: $(STAMP)
	$(BIN)/python -m pytest -m soak

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

check: $(STAMP)
	$(BIN)/robotd check

bench: $(STAMP)
	$(BIN)/python bench/pipeline.py
	$(BIN)/python bench/filters.py
	$(BIN)/python bench/map_real.py
	$(BIN)/python bench/drift.py
	$(BIN)/python bench/viewers.py --stalled 100 --slow
	$(BIN)/python bench/recording.py

# On the Raspberry Pi, as root: user, /opt/robotd venv, /etc/robotd/robotd.toml (kept if it
# exists), the systemd unit, enabled. See systemd/install.sh.
install:
	PYTHON=$(PYTHON) sh systemd/install.sh

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache *.egg-info tests/node/node_modules services/mapping/_bilinear.*.so build
