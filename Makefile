# Every target creates .venv when it is missing; only Python 3.11+ is needed on the machine. --no-compile: Python
# compiles the modules a process imports as it first imports them, not all of every package at install (half of
# the install's time).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SOCKET ?= $(CURDIR)/.demo/tether.sock

.PHONY: web demo demo-moonraker demo-can demo-spider demo-lidar demo-drone test test-loaded bench bench-smoke lint docs clean firmware-test firmware install fuzz check-units

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "tether needs Python 3.11 or newer"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip setuptools wheel
	$(BIN)/python -m pip install --quiet --no-compile -e '.[test,dev,docs,bench,plot,physics,web,browser]'
	touch $(STAMP)

DEMO = $(BIN)/python examples/demo.py --socket $(SOCKET) --web

# three.js for tether-web's 3D view, from the npm registry at build time (the lockfile pins it); without npm the
# page still serves its panel and says the 3D view needs this target.
WEB_STAMP := web/frontend/node_modules/.package-lock.json
$(WEB_STAMP): web/frontend/package.json web/frontend/package-lock.json
	cd web/frontend && npm ci --no-audit --no-fund --loglevel=error
web:
	@if command -v npm >/dev/null; then $(MAKE) --no-print-directory $(WEB_STAMP); \
	else echo "make web: npm is missing: tether-web serves the panel without the 3D view (install Node.js and npm)"; fi

# The vase on the printer: through the Arduino relay (demo), or with the winches on ODrive CAN (demo-can).
PRINT_VASE = $(BIN)/python examples/vase.py .demo/vase.gcode && $(DEMO) --program .demo/vase.gcode --speed 2 --config
demo: $(STAMP) web
	$(PRINT_VASE) examples/printer9.toml

demo-can: $(STAMP) web
	$(PRINT_VASE) examples/printer9-can.toml

demo-lidar: $(STAMP) web
	$(DEMO) --config examples/lidar.toml --program examples/lidar-scan.toml --then "lidar plot $(CURDIR)/.demo/lidar-scan.png"

demo-drone: $(STAMP) web
	$(DEMO) --config examples/drone.toml --program examples/drone-flight.toml

# The real Moonraker (its own venv under .cache/) on tetherd --sim's printer9 through the Klippy API socket, with
# Mainsail served against it when ../shared/clients/mainsail holds a build; benchy prints until Ctrl-C.
demo-moonraker: $(STAMP)
	$(BIN)/python -m tests.moonraker_util

# The simulated spider: stand up, walk forward, turn left, stop walking, then stop the job (feet settle to stand).
demo-spider: $(STAMP) web
	$(BIN)/python examples/demo.py --config examples/spider.toml --socket $(SOCKET) --web \
		--step "load examples/spider-live.toml" --step start --step "pose stand" --step "sleep 8" \
		--step "walk forward --speed 20" --step "sleep 12" --step "call status" \
		--step "walk turn-left --yaw-rate 0.1" --step "sleep 12" --step "walk stop" --step "sleep 6" \
		--step stop --step "sleep 6" --step status

# The whole suite, each test once: all but the real-time ones beside each other on the two cores, then the real-time
# core's and the hardware-in-loop relay and CAN tests under two CPU hogs (test-loaded).
PYTEST = $(BIN)/python -m pytest -q -n 2 --dist worksteal
test: $(STAMP) firmware-test web
	@command -v chromium >/dev/null || command -v chromium-browser >/dev/null || [ -n "$$CHROMIUM" ] || \
		echo "make test: no Chromium on this machine: the browser tests (tests/browser) will be SKIPPED"
	$(PYTEST) $(addprefix --ignore=,$(LOADED_TESTS))
	@$(MAKE) --no-print-directory test-loaded

# The core's and the hardware-in-loop relay and CAN tests with two CPU hogs at nice 0 keeping both cores busy, two
# at a time as make test runs the rest: their timing holds on a host that is anything but quiet.
LOADED_TESTS = tests/test_core.py tests/hil/test_relay.py tests/hil/test_can.py
test-loaded: $(STAMP) web
	$(BIN)/python -m tests.hogs -n 2 -- $(PYTEST) -p no:cacheprovider $(LOADED_TESTS)

# The Arduino relay's portable C++ core, built and tested on the host against the shared vectors.
CXX ?= g++
RELAY := firmware/arduino_relay
build/relay_core_test: $(RELAY)/relay_core.cpp $(RELAY)/relay_core.h $(RELAY)/test/test_core.cpp
	mkdir -p build
	$(CXX) -std=c++17 -O2 -Wall -Wextra -Werror -Wconversion -I$(RELAY) -o $@ $(RELAY)/relay_core.cpp $(RELAY)/test/test_core.cpp

firmware-test: build/relay_core_test
	build/relay_core_test $(RELAY)/test/vectors.txt

# The MEGA firmware itself (needs gcc-avr, avr-libc and arduino-core-avr; not part of test).
firmware:
	bash $(RELAY)/build_mega.sh build/arduino_relay

# 100k frames of hypothesis requests and random byte streams against a running tetherd (make test runs 1,500).
fuzz: $(STAMP)
	$(BIN)/python -m tests.fuzz --frames 100000

check-units: $(STAMP)
	systemd/check-units

bench: $(STAMP)
	$(BIN)/python -m bench.isolation
	$(BIN)/python -m bench.loop
	$(BIN)/python -m bench.socket
	$(BIN)/python -m bench.wire
	$(BIN)/python -m bench.cli
	$(BIN)/python -m bench.slcan
	$(BIN)/python -m bench.gcode
	$(BIN)/python -m bench.ik
	$(BIN)/python -m bench.planners
	$(BIN)/python -m bench.physics
	$(BIN)/python -m bench.web
	$(BIN)/python -m bench.recorder
	$(BIN)/python -m bench.startup

# Each benchmark that has a tiny size, at that size: a broken benchmark is caught as it breaks (CI runs this).
bench-smoke: $(STAMP)
	$(BIN)/python -m bench.isolation --smoke
	$(BIN)/python -m bench.ik --smoke
	$(BIN)/python -m bench.wire --smoke
	$(BIN)/python -m bench.cli --smoke
	$(BIN)/python -m bench.recorder --smoke
	$(BIN)/python -m bench.gcode --smoke
	$(BIN)/python -m bench.startup --smoke

# mypy cannot follow the editable install's import hook: give it a tree with the installed names.
# docs.generate (the reference pages' generator) is checked with the packages it reads.
TYPECHECK := build/typecheck
MODULES = $(shell find daemon protocol planners web -name '*.py' | sed 's|\.py$$||; s|/__init__$$||; s|/|.|g; s|^|-m tether.|')
lint: $(STAMP)
	$(BIN)/ruff check .
	mkdir -p $(TYPECHECK)/tether
	for pkg in daemon protocol planners web; do ln -sfn $(CURDIR)/$$pkg $(TYPECHECK)/tether/$$pkg; done
	MYPYPATH=$(TYPECHECK) $(BIN)/mypy $(MODULES) -m docs.generate

# The site into build/site. The reference pages are generated from the code (docs/generate.py): regenerated here,
# and one that differs from what is committed fails the target (then commit what it wrote).
docs: $(STAMP)
	$(BIN)/python -m docs.generate
	@if git rev-parse --git-dir >/dev/null 2>&1 && [ -n "$$(git status --porcelain -- docs/reference)" ]; then \
		git status --short -- docs/reference; echo "make docs: the generated pages above differ from the committed ones: commit them"; exit 1; fi
	$(BIN)/mkdocs build --strict

clean:
	rm -rf $(VENV) build *.egg-info .demo .pytest_cache .mypy_cache .ruff_cache web/frontend/node_modules

# System files for the service (the Python package itself is installed with pip: BINDIR is where its tetherd is).
# DESTDIR stages the files elsewhere (packaging, tests); an existing settings file is never overwritten.
PREFIX ?= /usr/local
BINDIR ?= $(PREFIX)/bin
SYSCONFDIR ?= /etc
UNITDIR ?= $(PREFIX)/lib/systemd/system
SYSUSERSDIR ?= $(PREFIX)/lib/sysusers.d
TMPFILESDIR ?= $(PREFIX)/lib/tmpfiles.d
DOCDIR ?= $(PREFIX)/share/doc/tether
RENDER = sed -e 's|@BINDIR@|$(BINDIR)|g' -e 's|@SYSCONFDIR@|$(SYSCONFDIR)|g'
install:
	install -d $(DESTDIR)$(UNITDIR) $(DESTDIR)$(SYSUSERSDIR) $(DESTDIR)$(TMPFILESDIR) $(DESTDIR)$(DOCDIR)
	install -d -m 2750 $(DESTDIR)$(SYSCONFDIR)/tether
	for unit in tetherd.service tetherd.socket tetherd@.service tetherd@.socket; do \
		$(RENDER) systemd/$$unit > $(DESTDIR)$(UNITDIR)/$$unit && chmod 0644 $(DESTDIR)$(UNITDIR)/$$unit; done
	install -m 0644 systemd/sysusers.conf $(DESTDIR)$(SYSUSERSDIR)/tether.conf
	$(RENDER) systemd/tmpfiles.conf > $(DESTDIR)$(TMPFILESDIR)/tether.conf && chmod 0644 $(DESTDIR)$(TMPFILESDIR)/tether.conf
	$(RENDER) systemd/realtime.conf > $(DESTDIR)$(DOCDIR)/realtime.conf && chmod 0644 $(DESTDIR)$(DOCDIR)/realtime.conf
	test -e $(DESTDIR)$(SYSCONFDIR)/tether/tether.toml || { cat examples/printer9.toml systemd/server.toml \
		> $(DESTDIR)$(SYSCONFDIR)/tether/tether.toml && chmod 0640 $(DESTDIR)$(SYSCONFDIR)/tether/tether.toml; }
