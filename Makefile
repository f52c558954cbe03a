# Two commands do all set-up on a fresh machine:  `make demo`  and  `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# apt packages: open3d needs libusb at import; camera runtimes: OpenNI2, and libfreenect
# (Kinect v1, with its fakenect player, which the tests use); openssl makes the locked-down
# Zenoh network's certificates (python -m tracker.transport.zenoh_secure).
APT_PACKAGES := libusb-1.0-0 libopenni2-0 libfreenect0.5 openssl
SUDO   := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
DEMO   := recordings/step-320x240.npz

.PHONY: setup demo test test-fast bench clean
setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@dpkg -s $(APT_PACKAGES) >/dev/null 2>&1 || { \
	  echo "installing apt packages: $(APT_PACKAGES)"; \
	  $(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq --no-install-recommends $(APT_PACKAGES); }
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,bench]'
	touch $@

# The main job: play the shipped recording at its recorded rate, publish every height on
# Zenoh (loopback) and into heights.csv, then score it against the recording's truth.
demo: setup
	$(BIN)/tracker --source $(DEMO) --csv heights.csv
	$(BIN)/tracker evaluate $(DEMO) --plot demo-eval.png

# Two workers (pytest-xdist): the CI machine's two cores. Every test stands alone (its own
# tmp_path, ports from the OS), so the order does not matter.
test: setup
	$(BIN)/python -m pytest -q -n 2

# The edit loop: everything but the tests marked slow (real-time processes, long renders).
test-fast: setup
	$(BIN)/python -m pytest -q -n 2 -m 'not slow'

bench: setup
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) heights.csv demo-eval.png .pytest_cache
