# Every target sets itself up: a fresh clone needs only python3 (3.11+) and make.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= out

.PHONY: help setup prepare vehicle check test lint typecheck unit systemd-tools gstreamer demo bench scenarios fault-matrix soak campaign fuzz clean

help:
	@echo "make demo   - fly a scenario and write its report, log and plot under $(OUT)/"
	@echo "make check  - lint, type-check and the unit tests, not the slow or integration ones (under a minute)"
	@echo "make test   - lint, type-check and run the whole test suite on two workers (under 10 min)"
	@echo "make vehicle - install the companion alone into $(VENV) (on the vehicle: no test or tuning tools)"
	@echo "make fuzz   - the fuzzers (MAVLink, frame stream, config, log reader) with FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) examples each"
	@echo "make bench  - run the performance benchmarks (writes bench-results.json)"
	@echo "make scenarios - fly every shipped scenario (oracle, baseline, rendered), write $(OUT)/scenarios.md and reports, then the robustness table ($(OUT)/robustness.md)"
	@echo "make fault-matrix - every fault on three scenarios, both flavours: $(OUT)/fault-matrix.md and .json"
	@echo "make soak   - a one-hour lockstep flight with faults every 1-2 min: memory, timing, log ($(OUT)/soak.json, .mcap; ~10 min)"
	@echo "make campaign - the gain search of configs/tune/ramp-gains.yaml (400 SITL flights), ranked under $(OUT)/tune/"

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev,sitl,ray]'
	touch $(STAMP)

# the numba kernels compiled into their cache before the first flight (sitl/warm_up.py)
WARM := $(VENV)/.warm
$(WARM): $(STAMP)
	$(BIN)/companion-sitl warm-up
	touch $(WARM)

setup: $(WARM)

# lint, the type check and the kernels' warm-up are independent and each holds one core: at once
prepare: $(STAMP)
	@$(MAKE) --no-print-directory -j2 lint typecheck $(WARM) systemd-tools

# the vehicle: what flies and nothing else (no extra: no SITL, plotting, test or campaign tools).
# filterpy requires matplotlib for its plotting helpers, which the companion never calls (it uses
# filterpy.kalman, which does not import it; tests/companion/test_imports.py), so filterpy goes in
# without its requirements and the product's other requirements are resolved without it
VEHICLE_REQS := $(VENV)/vehicle-requirements.txt
vehicle:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-deps .
	$(BIN)/python -c "from importlib.metadata import requires; \
		print(*(r for r in requires('flight-companion') if ';' not in r), sep='\n')" > $(VEHICLE_REQS)
	$(BIN)/python -m pip install --quiet --no-deps $$(grep '^filterpy' $(VEHICLE_REQS))
	grep -v '^filterpy' $(VEHICLE_REQS) > $(VEHICLE_REQS).rest
	$(BIN)/python -m pip install --quiet -r $(VEHICLE_REQS).rest
	@echo "installed the companion into $(VENV); pip's note that filterpy requires matplotlib is expected (see the Makefile)"

lint: $(STAMP)
	$(BIN)/ruff check companion sitl tests benchmarks
	$(BIN)/ruff format --check companion sitl tests benchmarks

typecheck: $(STAMP)
	$(BIN)/mypy

# two workers (pytest-xdist), each taking whole modules (tests/conftest.py groups by module), so
# that a module's fixtures (a flight, a wheel) are made once; the real-time flights share one group.
# The groups go out longest first as tests/conftest.py orders them (not by xdist's test count). The
# integration tests run against the wall clock and assert rates and latencies: they run after the
# others, never beside a CPU-bound test that would starve them
PYTEST := $(BIN)/python -m pytest -q -n 2 --dist loadgroup --no-loadscope-reorder
unit: $(WARM) systemd-tools gstreamer
	$(PYTEST) --durations=15 -m "not integration"
	$(PYTEST) --durations=15 -m integration

# the unit's test needs systemd-analyze; Debian machines have it, others get it here
systemd-tools:
	@command -v systemd-analyze >/dev/null || (apt-get update -qq && apt-get install -y -qq systemd >/dev/null)

# the gst:// camera tests need GStreamer and PyGObject (the `gst` extra, pyproject.toml). The venv's
# CPython is not Debian's, so Debian's python3-gi is not on its path: PyGObject is built from PyPI
# into the venv, against Debian's GStreamer and introspection data. Nothing is done where it works
GST_DEBS := gir1.2-gstreamer-1.0 gir1.2-gst-plugins-base-1.0 gstreamer1.0-plugins-base \
	libgirepository1.0-dev libcairo2-dev pkg-config gcc
gstreamer: $(STAMP) systemd-tools
	@$(BIN)/python -c "from companion.io.gstreamer import gstreamer_unavailable as u; raise SystemExit(u())" \
		2>/dev/null || { \
		missing=$$(for p in $(GST_DEBS); do dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null \
			| grep -q 'ok installed' || echo $$p; done); \
		if [ -n "$$missing" ]; then apt-get update -qq && \
			apt-get install -y -qq --no-install-recommends -o DPkg::Lock::Timeout=600 $$missing >/dev/null; fi; \
		$(BIN)/python -m pip install --quiet -e '.[gst]'; }

test: prepare
	@$(MAKE) --no-print-directory unit

# the inner loop: what `make test` runs but the tests marked slow or integration (pyproject.toml)
check: prepare gstreamer
	$(PYTEST) -m "not slow and not integration"

demo: $(WARM)
	$(BIN)/companion demo --out $(OUT)

bench: $(WARM)
	$(BIN)/python -m benchmarks --json bench-results.json

scenarios: $(WARM)
	$(BIN)/companion-sitl table --rendered --out $(OUT)/scenarios.md --reports $(OUT)/reports
	$(BIN)/companion-sitl robustness --jobs 2 --out $(OUT)/robustness.md --report $(OUT)/robustness.json

FUZZ_EXAMPLES ?= 20000
FUZZ_TESTS := tests/companion/io/test_mavlink_link_fuzz.py tests/companion/io/test_frame_stream_fuzz.py \
	tests/companion/test_config_fuzz.py tests/companion/record/test_reader_fuzz.py

fuzz: $(WARM)
	HYPOTHESIS_PROFILE=fuzz FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(BIN)/python -m pytest -q --timeout=0 $(FUZZ_TESTS)

fault-matrix: $(WARM)
	$(BIN)/companion-sitl fault-matrix --jobs 2 --table $(OUT)/fault-matrix.md --report $(OUT)/fault-matrix.json

soak: $(WARM)
	$(BIN)/companion-sitl soak exp-flat-floor --duration 3600 --report $(OUT)/soak.json --log $(OUT)/soak.mcap

campaign: $(WARM)
	$(BIN)/companion tune gains configs/tune/ramp-gains.yaml --out $(OUT)/tune/ramp-gains

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .mypy_cache .ruff_cache .hypothesis
