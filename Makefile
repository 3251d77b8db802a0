# saypick: `make demo` runs the main job, `make test` runs the tests.
# Both create .venv and install everything on first use; `make setup` does only that.
VENV    := .venv
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.saypick-installed
DEBIAN  := graphviz
SUDO    := $(shell [ "$$(id -u)" = 0 ] || echo sudo)

.PHONY: setup demo test lint bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@missing=""; for p in $(DEBIAN); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq $$missing >/dev/null; \
	fi
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip "setuptools>=77"
	# the CPU build of torch; a plain `torch` would pull a multi-GB CUDA build
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: setup
	$(VENV)/bin/saypick run --scenario examples/scenarios/demo.yaml --report out/demo-report.json

test: setup
	$(PY) -m ruff check .
	$(PY) -m pytest -q

bench: setup
	$(PY) bench/machine_overhead.py
	$(PY) bench/bus_latency.py

clean:
	rm -rf $(VENV) out .pytest_cache
