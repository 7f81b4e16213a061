# Two commands do all the set-up on a fresh machine:
#   make demo   -- create .venv, install DexTele with all its extras (capture too), run the demo on bundled data
#   make test   -- same set-up, then the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
export MUJOCO_GL ?= egl

.PHONY: demo test install clean

# Heavy dependencies first, pinned to what installs on CPU-only machines (see README "Quick start"):
# torch's CPU wheel before anything that pulls torch, and pin + placo together. Then every extra,
# capture included, and MediaPipe without its dependency pins (its numpy<2 cannot resolve beside pin 3.8's
# numpy>=2.3; the legacy `solutions` API DexTele uses runs on numpy 2.3: docs/capture-and-teleop.md).
MEDIAPIPE := mediapipe==0.10.21
$(VENV)/.deps: pyproject.toml
	python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q pin==3.8.0 placo==0.10.2
	$(PIP) install -q ".[all,capture]"
	$(PIP) install -q --no-deps $(MEDIAPIPE)
	touch $@

# Always reinstall the package itself (not editable), so the tests run the installed copy of the code.
install: $(VENV)/.deps
	$(PIP) install -q --no-deps --force-reinstall .

# make demo VIDEO=clip.mp4 captures the human motion from a video first (MediaPipe, installed above).
demo: install
	$(VENV)/bin/dextele demo $(if $(VIDEO),--video $(VIDEO))

test: install
	cd tests && ../$(PY) -m pytest -p no:cacheprovider

clean:
	rm -rf $(VENV) build *.egg-info
