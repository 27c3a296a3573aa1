# Two commands set up everything on a fresh machine: `make demo` and `make test`.
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
EXTRAS ?= sim,hardware,onnx,bench,ros,dev
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | md5sum | cut -c1-12)-$(subst $(comma),_,$(EXTRAS))
comma := ,
APT_PACKAGES := libegl1 libgl1 libgles2 libegl-mesa0 libgl1-mesa-dri libosmesa6 libusb-1.0-0 libgomp1 gcc libc6-dev
export MUJOCO_GL ?= egl

.PHONY: setup sysdeps venv test lint typecheck pytest demo bench clean

setup: sysdeps venv

sysdeps:
	@bash scripts/install_sysdeps.sh $(APT_PACKAGES)

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[$(EXTRAS)]"
	$(PY) scripts/check_opencv.py --repair
	@rm -f $(VENV)/.installed-*
	@touch $(STAMP)

lint: setup
	$(VENV)/bin/ruff check src tests benchmarks scripts

typecheck: setup
	$(VENV)/bin/mypy

pytest: setup
	$(VENV)/bin/pytest -q

test: setup
	$(VENV)/bin/ruff check src tests benchmarks scripts
	$(VENV)/bin/mypy
	$(VENV)/bin/pytest -q

demo: setup
	$(VENV)/bin/activescrew demo

bench: setup
	$(PY) benchmarks/plane_fit.py

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache .ruff_cache
