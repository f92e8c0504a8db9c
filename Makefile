# The README's two commands are `make demo` (main job) and `make test` (test suite).
# Both install everything first, so they work on a fresh machine.
PYTHON ?= python3
PIP := $(PYTHON) -m pip
# Headless MuJoCo rendering through EGL (Mesa llvmpipe on a machine without a GPU).
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl
APT_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1
# The headless browser that tests/test_leaderboard_site.py opens the leaderboard site in (`make test` only).
TEST_APT_PACKAGES := chromium

.PHONY: install system-deps demo test lint bench reproduce reproduce-quick

system-deps:
	@if command -v dpkg-query >/dev/null 2>&1; then \
	  missing=""; for p in $(APT_PACKAGES); do dpkg-query -W -f='$${Status}' $$p 2>/dev/null | grep -q "ok installed" || missing="$$missing $$p"; done; \
	  if [ -n "$$missing" ]; then \
	    echo "installing$$missing (headless rendering)"; \
	    SUDO=""; [ "$$(id -u)" = 0 ] || SUDO=sudo; \
	    $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq $$missing; \
	  fi; \
	fi

# torch is pinned to the CPU build the tests run on, a release that exists for every platform on PyPI;
# any torch>=2.2 works. One pip call resolves both. Where the interpreter already has the build backend that
# pyproject's [build-system] asks for (setuptools >= 77), pip builds the editable wheel with it instead of
# installing a fresh copy into an isolated build environment first (3 s against 7 s); elsewhere it isolates.
# (`=`: the check runs only when `install` uses it, not on every make command.)
BUILD_ISOLATION = $(shell $(PYTHON) -c "import setuptools, sys; sys.exit(int(setuptools.__version__.split('.')[0]) < 77)" 2>/dev/null && echo --no-build-isolation)
install: system-deps
	$(PIP) install -q $(BUILD_ISOLATION) "torch==2.13.0" -e ".[dev,docs,ray,tensorboard,video,hub,onnx]"

# The docs site (mkdocs.yml, docs/) into roa-gym-out/site/; --strict fails on a broken link or reference.
.PHONY: docs
docs: install
	NO_MKDOCS_2_WARNING=1 $(PYTHON) -m mkdocs build --strict

demo: install
	roa-gym evaluate

.PHONY: test-deps
test-deps:
	@$(MAKE) --no-print-directory system-deps APT_PACKAGES="$(TEST_APT_PACKAGES)"

# The whole suite (the tests marked slow included) and the docstring examples of roa_gym/ (pyproject's addopts).
test: install test-deps
	$(PYTHON) -m pytest -q -n 2 --dist loadgroup --durations=15

# The edit loop (75 s on 2 cores): everything but the tests marked slow. It skips the install step, so
# run `make install` (or `make test`) once first.
.PHONY: test-fast
test-fast:
	$(PYTHON) -m pytest -q -n 2 --dist loadgroup -m "not slow" --durations=10

lint:
	ruff check .

bench: install
	$(PYTHON) evaluations/benchmarks/cubic_scaling.py

# The paper's experiments (Havens et al. 2022): evaluations/results/paper.md and evaluations/figures/paper/.
# Hours on 2 cores (pixel rollouts render every frame); `roa-gym reproduce --only NAME ...` runs some.
reproduce: install
	roa-gym reproduce

# The same at small budgets (a few minutes): a smoke run, written to roa-gym-out/reproduce-quick/.
reproduce-quick: install
	roa-gym reproduce --quick
