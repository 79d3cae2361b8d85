# Two commands on a fresh clone:  `make demo`  and  `make test`.
# Python >= 3.12 is found through pyenv's .python-version (or PYTHON=...); uv (pinned) is
# installed from PyPI into .tools/, the locked environment (uv.lock) into .venv/.

PYTHON ?= $(shell command -v python3.12 2>/dev/null || ls -d $$HOME/.pyenv/versions/3.12*/bin/python3.12 2>/dev/null | tail -n 1 || echo python3)
UV_VERSION := 0.13.13
UV := .tools/bin/uv
export UV_PYTHON_DOWNLOADS := never
export UV_PYTHON := $(PYTHON)
JOBS ?= 2
OUT ?= runs/demo

.PHONY: demo test test-slow test-all lint bench study clean env

$(UV):
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else "probgrasp needs Python >= 3.12; set PYTHON=/path/to/python3.12")'
	$(PYTHON) -m venv .tools
	.tools/bin/pip install --quiet --disable-pip-version-check uv==$(UV_VERSION)

.venv/.synced: uv.lock pyproject.toml | $(UV)
	$(UV) sync --frozen --compile-bytecode
	@touch $@

env: .venv/.synced

demo: .venv/.synced
	.venv/bin/probgrasp demo --out $(OUT) --force

test: .venv/.synced
	.venv/bin/python -m pytest -n $(JOBS) -m "not slow" --durations=10

test-slow: .venv/.synced
	.venv/bin/python -m pytest -n $(JOBS) -m slow --durations=10 || [ $$? -eq 5 ]  # 5: none collected

test-all: .venv/.synced
	.venv/bin/python -m pytest -n $(JOBS)

# lint-imports checks the layers contract (pyproject) on the installed layout: the layer folders
# become subpackages of probgrasp only in the wheel, so the wheel is built (from the sdist, so no
# stale build/ leftovers ride along) and installed into a temporary directory, and read there
# (lint-imports puts its working directory first on sys.path; python -S reads no .pth files, so
# the editable install's import hook, which would resolve the package to this tree, stays out)
SITE = $(shell .venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])' 2>/dev/null)
lint: .venv/.synced
	.venv/bin/ruff check .
	@tree=$$(mktemp -d) && trap 'rm -rf "$$tree"' EXIT && \
	  $(UV) build --quiet --python .venv/bin/python --out-dir "$$tree/dist" . && \
	  $(UV) pip install --python .venv/bin/python --quiet --no-deps --no-compile --target "$$tree/site" \
	    "$$tree"/dist/*.whl && \
	  cd "$$tree/site" && PYTHONPATH="$(SITE)" $(CURDIR)/.venv/bin/python -S -c \
	    'from importlinter.cli import lint_imports_command; lint_imports_command()' \
	    $(CURDIR)/pyproject.toml --no-cache

bench: .venv/.synced
	.venv/bin/python -m benchmarks.run

# the closed loop at 1,000 episodes per engine and true-pose setting, as sweeps (probgrasp sweep;
# resumable: a second `make study` continues): SWEEP_ARGS="--scheduler tcp://HOST:8786" runs it
# on a Dask cluster, SWEEP_ARGS="--workers N" sizes the local one
SWEEP_ARGS ?=
study: .venv/.synced
	@for pose in paper prior; do d=runs/study-$$pose; \
	  .venv/bin/probgrasp sweep benchmarks/sweeps/study-$$pose.toml --out $$d $(SWEEP_ARGS) \
	    $$([ -f $$d/manifest.json ] && echo --resume) || exit 1; done

clean:
	rm -rf .venv .tools runs .pytest_cache
