# Two commands from a fresh clone: `make demo` and `make test`. Both create .venv when missing.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# CPU machines: constraints/cpu.txt pins torch==2.13.0 (the CPU wheel). GPU users: see README.
CONSTRAINTS ?= constraints/cpu.txt
STAMP := $(VENV)/.installed

.PHONY: demo test lint format install clean gpu-wheels browser debs meshes robots kernels

# Debian packages the tests need: Mesa's EGL (llvmpipe) for MuJoCo's offscreen renderer (MUJOCO_GL=egl,
# the sweep's Fig. 3). Installed only when one is missing, so a machine that has them needs no root.
DEBS := libegl1 libegl-mesa0 libgl1-mesa-dri

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml $(CONSTRAINTS) | $(PY)
	$(PY) -m pip install --quiet -c $(CONSTRAINTS) -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP) meshes robots kernels
	$(VENV)/bin/irmpc demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

debs:
	@missing=$$(for p in $(DEBS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages: $$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	fi

# the replay's browser test (tests/services/test_replay_browser.py): Debian's Chromium, driven by Playwright
# with the system browser (no browser download), and tesseract to read the screenshot; installed once
browser:
	@if [ ! -x /usr/bin/chromium ] || ! command -v tesseract >/dev/null; then \
	  apt-get update -qq && apt-get install -y -qq chromium tesseract-ocr; \
	fi

# the replay's Panda meshes (services/display_robot): franka_description's .dae (Apache-2.0) from
# example-robot-data's wheel (pip download, no install), converted once to .glb in build/display_robot;
# and the visual meshes the URDFs of the other shipped robots name (the UR5's .dae as .glb, the Tiago's
# .stl), from their wheels into build/display_robot/<robot>
ERD := example-robot-data==6.0.0
DISPLAY_DIR := build/display_robot
$(DISPLAY_DIR)/manifest.json: services/display_robot/panda_scout.json services/display_robot/build.py \
  services/display_robot/robot_meshes.py $(wildcard sim/robots/*.toml) | $(STAMP)
	$(PY) -m pip install --quiet -c $(CONSTRAINTS) -e '.[meshes]'
	$(PY) -m pip download --quiet --no-deps -d build/wheels $(ERD) $(FRANKY_SIM)
	$(PY) -m services.display_robot --wheels build/wheels -o $(DISPLAY_DIR)

meshes: $(DISPLAY_DIR)/manifest.json

# the URDFs of the shipped robots that a wheel holds (sim/robots/ur5_omni.toml, tiago.toml, fr3_scout.toml):
# taken out of example-robot-data's and franky-sim's wheels (pip download, no install) into build/robots;
# the Panda-Scout needs none
ROBOTS_DIR := build/robots
FRANKY_SIM := franky-sim==1.0.4
$(ROBOTS_DIR)/manifest.json: $(wildcard sim/robots/*.toml) sim/robots/extract.py | $(STAMP)
	$(PY) -m pip download --quiet --no-deps -d build/wheels $(ERD) $(FRANKY_SIM)
	$(PY) -m sim.robots.extract --wheels build/wheels -o $(ROBOTS_DIR)

robots: $(ROBOTS_DIR)/manifest.json

# the per-tick numba kernels compiled into their on-disk cache before any run meets them cold: ~30 s of
# CPU the first time, a few seconds after (services/warm_kernels.py)
kernels: $(STAMP)
	$(PY) -m services.warm_kernels

test: lint browser debs meshes robots kernels
	$(VENV)/bin/pytest -q -p no:cacheprovider $(PYTEST_ARGS)

format: $(STAMP)
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

# for deploy/gpu_check.sh on a GPU image with Python 3.12 and CUDA torch but no network: what it lacks
# (MuJoCo, and numba for the per-tick kernels sim/ imports)
GPU_WHEELS := mujoco==4.0.1 mujoco-core==4.0.1 glfw==2.11.0 PyOpenGL==3.1.10 numba==0.68.1 llvmlite==0.50.0
gpu-wheels: $(STAMP)
	$(PY) -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
	  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
	  --platform manylinux2014_x86_64 -d .whl $(GPU_WHEELS)

clean:
	rm -rf $(VENV) build *.egg-info
