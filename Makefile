# Everything runs from a virtual environment in the repository, built on first use.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: setup test demo bench clean

setup: $(STAMP)

# torch is pinned and installed first: any other torch request pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[edge,export,dev]'
	touch $(STAMP)

test: setup
	$(PY) -m pytest -q

demo: setup
	$(PY) -m edge.demo $(DEMO_ARGS)

bench: setup
	$(PY) -m benchmarks.decode_throughput

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
