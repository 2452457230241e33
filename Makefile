# The two set-up commands of the README: `make demo` and `make test`.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test lint typecheck pytest hil-deps clean

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

## The main job on the embedded default.
demo: $(STAMP)
	$(VENV)/bin/saroa demo

## The whole test suite: ruff, mypy, pytest (HIL included).
test: $(STAMP) hil-deps
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy planning drivers safety service benchmarks
	$(VENV)/bin/pytest

## Debian packages the HIL tests need (user-mode Linux ships vcan; docker-compose validates the compose file).
hil-deps:
	@command -v linux.uml >/dev/null 2>&1 && command -v docker-compose >/dev/null 2>&1 && command -v insmod >/dev/null 2>&1 \
	  || { if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq user-mode-linux kmod iproute2 docker-compose >/dev/null; \
	       else echo "hil-deps: run as root to install user-mode-linux, kmod, iproute2, docker-compose"; fi; }

clean:
	rm -rf $(VENV) build *.egg-info
