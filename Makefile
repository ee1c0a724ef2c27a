# Two entry points: `make demo` and `make test`. Each creates .venv and installs the package
# (with its test extras) on first use; the stamp file is refreshed when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.d2hc-installed
DEMO_OUT ?= demo_out

.PHONY: demo test install clean

install: $(STAMP)

$(STAMP): pyproject.toml
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || (echo "installing libusb-1.0-0 (needed by open3d)"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

demo: $(STAMP)
	$(PY) -m pipeline.demo $(DEMO_OUT)

clean:
	rm -rf $(VENV) $(DEMO_OUT) *.egg-info
