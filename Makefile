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
## The HIL tests (user-mode Linux guests: mostly waiting on one guest CPU) run beside the
## rest, in a pytest of their own whose report follows the main one; either failing fails.
test: $(STAMP) hil-deps
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy planning drivers safety service benchmarks
	@log=$$(mktemp); \
	$(VENV)/bin/pytest -m hil > $$log 2>&1 & hil=$$!; \
	$(VENV)/bin/pytest -m "not hil"; rest=$$?; \
	wait $$hil; hilrc=$$?; \
	echo "==================== hardware-in-loop tests (pytest -m hil) ===================="; \
	cat $$log; rm -f $$log; \
	echo "pytest exit codes: main $$rest, hil $$hilrc"; \
	test $$rest -eq 0 && test $$hilrc -eq 0

## Debian packages the HIL tests need: user-mode Linux ships vcan (this kernel has no AF_CAN);
## gcc + libc6-dev build the small ptrace shim UML needs on AMX hosts (tests/hil/xstate_shim.c);
## docker-compose validates docker-compose.yml.
HIL_TOOLS := linux.uml insmod ip gcc docker-compose
hil-deps:
	@missing=""; for t in $(HIL_TOOLS); do command -v $$t >/dev/null 2>&1 || missing="$$missing $$t"; done; \
	  test -e /usr/include/stdio.h || missing="$$missing libc6-dev"; \
	  if [ -n "$$missing" ]; then \
	    if [ "$$(id -u)" = 0 ]; then echo "hil-deps: installing for:$$missing"; \
	      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
	        user-mode-linux kmod iproute2 gcc libc6-dev docker-compose >/dev/null; \
	    else echo "hil-deps: missing$$missing; run as root to install them"; fi; \
	  fi

clean:
	rm -rf $(VENV) build *.egg-info
