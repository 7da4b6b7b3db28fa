# gear_twin: all set-up happens here, so the two commands in the README work on a fresh machine.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= out/demo
# The venv is rebuilt only when the pinned dependencies or the package metadata change.
STAMP := $(VENV)/.installed-$(shell cat requirements.txt constraints.txt setup.py setup.cfg 2>/dev/null | sha1sum | cut -c1-12)

.PHONY: setup demo test bench lint colcon clean

# The numba kernels are compiled once here (tens of seconds; again only when a kernel source
# changes), so the node, demo and tests start in seconds.
KERNELS := $(VENV)/.kernels-compiled

setup: $(STAMP) $(KERNELS)

$(KERNELS): $(STAMP) $(wildcard gear_twin/*.py gear_twin/*/*.py)
	@echo "== compiling the twin's numba kernels once (about 60 s on 2 cores; cached in gear_twin/*/__pycache__)"
	$(VENV)/bin/gear_twin_node --compile-only
	@touch $@

$(STAMP):
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.txt -c constraints.txt
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	@# setup.cfg puts console scripts in lib/gear_twin (where `ros2 run` looks); link them onto PATH.
	@for s in $(VENV)/lib/gear_twin/*; do ln -sf "$$(realpath $$s)" $(VENV)/bin/; done
	@rm -f $(VENV)/.installed-*
	@touch $@

demo: setup
	$(VENV)/bin/gear_twin_demo --config config/paper_gearset.yaml --out $(OUT)

test: setup
	$(PY) -m pytest -q -p no:cacheprovider test

bench: setup
	@for b in bench/*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

colcon: $(STAMP)
	bash .ci/colcon_check.sh

clean:
	rm -rf $(VENV) build install log out cache *.egg-info
