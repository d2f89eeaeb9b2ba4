# The two commands of the README: `make demo` (the main job) and `make test` (the suite).
# Both create ./.venv and install slopemap into it first, so a fresh machine needs only Python 3.11.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: demo test bench install install-dev clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	touch $@

install-dev: $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/slopemap demo

test: $(VENV)/.installed
	$(PY) -m pytest -q -ra -n 2 --dist loadgroup

bench: $(VENV)/.installed
	$(PY) bench/recorder.py
	$(PY) bench/ftp.py
	$(PY) bench/zenoh.py

# On the site computer, as root: user, venv in /opt/slopemap, config, systemd unit, udev rules.
install:
	systemd/install.sh

clean:
	rm -rf $(VENV) demo-data .pytest_cache
