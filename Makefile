# Two commands do the whole set-up on a fresh machine (Python 3.11):
#   make demo   - create .venv, install, run the end-to-end demo on the embedded simulator (outputs in logs/demo/)
#   make test   - create .venv, install, run the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	# pyrealsense2 (the RealSense SDK) loads the system's libusb-1.0: installed here with apt when we are root
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	    { apt-get install -y -qq libusb-1.0-0 || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }; } \
	    >/dev/null; } || \
	    { echo "install libusb-1.0 first (Debian/Ubuntu: sudo apt-get install libusb-1.0-0), then run make again"; exit 1; }
	$(PY) -m venv $(VENV)
	# torch pinned to the CPU build on this machine's disk; an unpinned torch pulls a 5 GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m dprl_flight.cli.demo --out logs/demo

# two workers: the real-time flights in two groups, each on one worker (tests/conftest.py), the CPU-bound tests
# around them; -rs lists each skipped test with its reason (the real-autopilot tests say "not run: ..." without their
# binaries); --durations shows where the time went
test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadgroup -rs --durations=15

bench: $(STAMP)
	$(BIN)/dprl-sim bench --envs 64 --steps 1000

clean:
	rm -rf $(VENV) logs/demo
