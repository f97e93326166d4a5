# selfgeom: `make demo` runs the main job, `make test` the test suite.
# Both create or update the project's virtual environment (.venv) when needed.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.selfgeom-env
TORCH  ?= torch==2.13.0
CONSTRAINTS := requirements/constraints.txt

.PHONY: demo test test-fast env lock clean-env bench

demo: $(STAMP)
	$(VENV)/bin/selfgeom demo

test: $(STAMP)
	$(PY) -m pytest -q

# The inner loop: every test not marked slow (tests/conftest.py lists the slow ones); about 3 minutes here.
test-fast: $(STAMP)
	OMP_NUM_THREADS=1 $(PY) -m pytest -q -m "not slow"

env: $(STAMP)

# torch first (a local CPU build here; GPU users keep their CUDA build since the package asks for torch>=2.4),
# then the package with its extras, pinned to the set CI used. Test-only packages that must skip their
# dependency resolution (DA3's network and metric code) come last, with --no-deps.
$(STAMP): pyproject.toml $(CONSTRAINTS) requirements/nodeps.txt
	@# Open3D (TSDF fusion of the DA3 protocol) needs libusb on Debian.
	ldconfig -p | grep -q libusb-1.0.so.0 || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -c $(CONSTRAINTS) -e ".[dask,eval,da3,test]"
	$(PY) -m pip install -q --no-deps -c $(CONSTRAINTS) -r requirements/nodeps.txt
	touch $(STAMP)

# Record the exact package set of this environment (what CI installs).
lock: $(STAMP)
	$(PY) -m pip freeze --exclude-editable | grep -v '^selfgeom' > $(CONSTRAINTS)

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do $(PY) $$b || exit 1; done

clean-env:
	rm -rf $(VENV)
