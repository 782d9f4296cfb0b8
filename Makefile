# The two set-up-and-go commands of impep: `make demo` and `make test`.
# Each creates the virtual environment on first use (the stamp records that it is done and is
# refreshed when pyproject.toml or the lock changes), then runs. The environment is installed
# from the lock, constraints.txt (every distribution pinned), so a fresh machine next year gets
# the versions the suite was run with; `make lock` re-resolves pyproject.toml and rewrites it.

PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.impep-installed
DEMO_OUT ?= demo-output

LOCK   := constraints.txt

.PHONY: demo test lint bench clean-venv lock

$(STAMP): pyproject.toml $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip install -c $(LOCK) -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/impep demo --out $(DEMO_OUT)

# The suite runs on every core (pytest-xdist; each file on one worker, so a file's module-scoped
# fixtures are built once) with a per-test time limit, so a hang fails instead of stalling CI.
test: $(STAMP) system-deps
	$(BIN)/python -m pytest -n auto --dist loadfile --timeout 900

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/impep bench --quick

clean-venv:
	rm -rf $(VENV)

# Re-resolve pyproject.toml's ranges in a scratch venv (newest versions they allow) and write
# the result as the lock. Run the suite on the new lock before committing it.
LOCK_VENV := .lock-venv
lock:
	rm -rf $(LOCK_VENV)
	$(PYTHON) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/python -m pip install -q --upgrade pip
	$(LOCK_VENV)/bin/python -m pip install -q -e ".[dev]"
	{ echo "# The lock of impep's environment: every distribution \`make\` installs, pinned to the versions"; \
	  echo "# the suite was last run with (Python 3.11, Linux x86_64). \`make\` installs with \`pip install -c"; \
	  echo "# constraints.txt\`; \`make lock\` resolves pyproject.toml afresh in a scratch venv and rewrites it;"; \
	  echo "# \`impep doctor\` reports any installed version that differs. Generated $$(date -u +%Y-%m-%d) by make lock."; \
	  $(LOCK_VENV)/bin/python -m pip freeze --exclude-editable | grep -v '^impep\b' | sort -f; } > $(LOCK).new
	mv $(LOCK).new $(LOCK)
	rm -rf $(LOCK_VENV)
	@echo "lock: $(LOCK) rewritten; run make test before committing it"

# --- system tools of the presentation and hardware tests ------------------------------------
# The window backend is tested under Debian's Xvfb with keys from xdotool, the browser backend
# in Debian's chromium (driven by Playwright), audio through PortAudio into a private
# PulseAudio null sink (libportaudio2, pulseaudio, ALSA's pulse plugin), USB discovery with
# libusb. `make test` installs them with apt-get when a tool is missing (CI runs as root on a
# fresh machine): a no-op when all are there; when apt-get is not available (or fails) it says
# so and the tests that need them are skipped with the reason.
SYSTEM_TOOLS    := Xvfb xdotool chromium pulseaudio
SYSTEM_PACKAGES := xvfb xauth xdotool chromium libgl1-mesa-dri libglx-mesa0 fonts-dejavu-core \
                   libportaudio2 pulseaudio libasound2-plugins libusb-1.0-0

.PHONY: system-deps
system-deps:
	@missing=""; for tool in $(SYSTEM_TOOLS); do \
	  command -v $$tool >/dev/null 2>&1 || missing="$$missing $$tool"; done; \
	if [ -z "$$missing" ]; then echo "system-deps: $(SYSTEM_TOOLS) present"; exit 0; fi; \
	if ! command -v apt-get >/dev/null 2>&1; then \
	  echo "system-deps: skipping: missing$$missing and no apt-get on this machine (the window/browser tests will be skipped)"; exit 0; fi; \
	sudo=""; [ "$$(id -u)" = 0 ] || sudo="sudo -n"; \
	echo "system-deps: installing $(SYSTEM_PACKAGES) (missing:$$missing)"; \
	( $$sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$sudo apt-get install -y -qq \
	    --no-install-recommends $(SYSTEM_PACKAGES) ) \
	  || echo "system-deps: apt-get failed (the window/browser tests will be skipped)"
