# surgical3d — `make install` sets up everything (system packages included), `make test` checks it.
PYTHON ?= python3
PIP := $(PYTHON) -m pip
# Debian packages for offscreen OpenGL: Mesa EGL (llvmpipe) and OSMesa as the fallback.
SYSTEM_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libosmesa6 libgl1

.PHONY: help install system-packages test test-all lint bench demo clean

help:  ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-16s %s\n", $$1, $$2}'

system-packages:  ## apt-get the OpenGL libraries (skipped when present)
	@if dpkg -s $(SYSTEM_PACKAGES) >/dev/null 2>&1; then echo "system packages present"; else \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $(SYSTEM_PACKAGES); fi

install: system-packages  ## system packages + CPU torch + surgical3d (editable) with dev, interop, ray and view extras
	$(PIP) install -q "torch==2.13.0"
	$(PIP) install -q -e ".[dev,interop,ray,view]"
	@# pyrender pins PyOpenGL 3.1.0, which cannot drive OSMesa; 3.1.10 renders with EGL and OSMesa.
	$(PIP) install -q "PyOpenGL==3.1.10" 2>&1 | grep -v "pyrender .* requires PyOpenGL==3.1.0" || true
	$(PYTHON) -c "import surgical3d, pyrender, pxr, torch; print('surgical3d', surgical3d.__version__, 'torch', torch.__version__)"

# One pytest worker per core (pytest-xdist), each test file on one worker so that its module
# fixtures are built once: 1.4x faster on the 2-core CI machine.
XDIST := -n auto --dist loadfile

test:  ## the default suite (CI runs this)
	$(PYTHON) -m pytest -q $(XDIST)

test-all:  ## also the slow tests
	$(PYTHON) -m pytest -q $(XDIST) -m "slow or not slow"

lint:  ## ruff and mypy
	$(PYTHON) -m ruff check surgical3d tests benchmarks
	$(PYTHON) -m ruff format --check surgical3d tests benchmarks
	$(PYTHON) -m mypy surgical3d

bench:  ## speed figures (benchmarks/*.py print them)
	$(PYTHON) benchmarks/render.py

demo:  ## the README quickstart
	surgical3d render --recipe quickstart --out data/quickstart
	surgical3d validate data/quickstart

clean:  ## remove caches and the demo dataset
	rm -rf data/quickstart .pytest_cache .ruff_cache .mypy_cache
