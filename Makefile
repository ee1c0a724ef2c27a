# Two entry points: `make demo` and `make test`. Each creates .venv and installs the package
# (with its test extras) on first use; the stamp file is refreshed when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.d2hc-installed
DEMO_OUT ?= demo_out

.PHONY: demo test test-all install clean

install: $(STAMP)

# System packages, installed when missing and this is root with apt (elsewhere: install them
# yourself): libusb-1.0-0, which open3d loads, and chromium, which the report's page test drives.
SYSTEM_PACKAGES := $(if $(shell ldconfig -p | grep -q 'libusb-1.0.so.0' || echo missing),libusb-1.0-0) \
	$(if $(shell command -v chromium),,chromium)
CAN_APT := $(and $(filter 0,$(shell id -u)),$(shell command -v apt-get))
# setuptools' note that an install is editable says nothing a user acts on
QUIET_BUILD := PYTHONWARNINGS="ignore:Editable installation"

$(STAMP): pyproject.toml
	@$(if $(strip $(SYSTEM_PACKAGES)),$(if $(CAN_APT),echo "installing $(strip $(SYSTEM_PACKAGES))"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
		$(SYSTEM_PACKAGES) >/dev/null,echo "missing system packages: $(strip $(SYSTEM_PACKAGES)) (install them with your package manager)"),true)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(QUIET_BUILD) $(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

# The suite runs in TEST_WORKERS processes (pytest-xdist), a test file per process at a time.
# On 2 AVX2 cores from a cold compile cache the tests took 9.1 min with 2, 11.7 min with 3
# (the tests' own clusters then fight for the cores) and 12.9 min in one process.
TEST_WORKERS ?= 2

test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

test-all: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile -m '' tests

demo: $(STAMP)
	$(PY) -m pipeline.demo $(DEMO_OUT)

clean:
	rm -rf $(VENV) $(DEMO_OUT) *.egg-info
