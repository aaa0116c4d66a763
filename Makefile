# vanp: the two commands are `make serve` and `make test`. Everything installs from this repo's files.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
MODEL ?= artifacts/default
HOST ?= 127.0.0.1
PORT ?= 8000
# Tests and benchmarks default to one thread per process (see docs/benchmarks.md for why).
export OMP_NUM_THREADS ?= 1
export MKL_NUM_THREADS ?= 1
export OMP_WAIT_POLICY ?= PASSIVE
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup test serve bench lint up default-model clean compose-e2e compose-train-e2e floors-check constraints

$(STAMP): pyproject.toml constraints/serve.txt
	@bash .ci/system-deps.sh
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -c constraints/serve.txt -e '.[train,sim,serve,ros2,client,dev]'
	@# tritonserver for tests/export/test_triton_server.py: nvidia-pytriton's binary (x86-64, glibc >= 2.35) and
	@# numpy<2 for its python-backend stub, outside the venv's resolution (pytriton pins numpy<2; vanp runs 2).
	@$(BIN)/python -m pip install --quiet --no-deps --upgrade --target $(VENV)/triton "nvidia-pytriton==0.7.0" "numpy>=1.26,<2" \
		|| echo "note: nvidia-pytriton did not install here (needs x86-64, glibc >= 2.35); the Triton server tests will skip"
	@touch $(STAMP)

setup: $(STAMP)

# One pytest worker per core, whole files per worker (module fixtures stay shared; session fixtures are
# built once per worker). TEST_WORKERS=0 runs serially.
TEST_WORKERS ?= 2

test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# Extra flags for the default-model build (`--quick`: tiny sizes, a smoke build; the tests use it).
DEFAULT_MODEL_FLAGS ?=

$(MODEL)/policy.onnx: | $(STAMP)
	$(BIN)/vanp-train default-model --out $(MODEL) $(DEFAULT_MODEL_FLAGS)

default-model: $(MODEL)/policy.onnx

# `make serve` installs the serve extra alone (no torch: ~0.2 GB, docs/install.md) into its own venv and
# serves the committed artifacts/default. Only a missing model (another MODEL, or a deleted default)
# pulls in the training install to build it.
SERVE_VENV ?= .venv-serve
SERVE_STAMP := $(SERVE_VENV)/.installed

ifneq ($(abspath $(SERVE_VENV)),$(abspath $(VENV)))  # SERVE_VENV=$(VENV): serve from the full install
$(SERVE_STAMP): pyproject.toml constraints/serve.txt
	@test -x $(SERVE_VENV)/bin/python || $(PY) -m venv $(SERVE_VENV)
	$(SERVE_VENV)/bin/python -m pip install --quiet --upgrade "pip>=24"
	$(SERVE_VENV)/bin/python -m pip install --quiet -c constraints/serve.txt -e '.[serve]'
	@touch $@
endif

# The model is a prerequisite only when it is missing: then the training install ($(STAMP)) builds it.
serve: $(SERVE_STAMP) $(if $(wildcard $(MODEL)/policy.onnx),,$(MODEL)/policy.onnx)
	$(SERVE_VENV)/bin/vanp-serve --model $(MODEL) --host $(HOST) --port $(PORT) --zenoh

bench: $(STAMP)
	$(BIN)/python bench/run.py

lint: $(STAMP)
	$(BIN)/ruff check service training export tests bench

up:
	docker compose up --build

# `docker compose up` for real, alone (tests/docker/test_compose_up.py, also part of `make test`): a Docker
# engine (the running one, or a private dockerd it starts and stops), the images built, the stack up on
# 127.0.0.1, HTTP/Zenoh/scaling/health checks, `down -v`. Skips, saying why, where no engine can be had.
compose-e2e: $(STAMP)
	$(BIN)/python -m pytest -q -rs tests/docker/test_compose_up.py

# Slow, not in `make test`: the CPU training image built from PyPI alone (~5 GB), `vanp-train --help` in it,
# and `docker compose --profile train up` training the --quick model the services then load.
compose-train-e2e: $(STAMP)
	VANP_DOCKER_TRAIN=1 $(BIN)/python -m pytest -q -rs -s tests/docker/test_train_image.py

clean:
	rm -rf $(VENV) $(SERVE_VENV) .pytest_cache

# The serve, ros2 and client extras' full dependency closure as resolved now (pinned; `make setup` and docker/ install with it).
# protobuf < 7: the dev extra's tritonclient[grpc] needs it, and `make setup` installs serve and dev together.
constraints:
	rm -rf build/lock-venv && $(PY) -m venv build/lock-venv
	build/lock-venv/bin/python -m pip install --quiet --upgrade "pip>=24"
	build/lock-venv/bin/python -m pip install --quiet --dry-run --ignore-installed --report build/serve-report.json '.[serve,ros2,client]' 'protobuf<7'
	$(PY) .ci/lock.py build/serve-report.json > constraints/serve.txt.tmp && mv constraints/serve.txt.tmp constraints/serve.txt

# The serve extra installed AT its floors (.ci/floors.py) in a fresh venv, then the torch-free service smoke tests.
# About 2-4 min with a warm pip cache (docs/reliability.md has the last result); not part of `make test`.
FLOORS_VENV ?= build/floors-venv
FLOORS_TESTS ?= tests/service/test_fuzz_http.py tests/export/test_committed_artifact.py
floors-check:
	rm -rf $(FLOORS_VENV) && $(PY) -m venv $(FLOORS_VENV)
	$(FLOORS_VENV)/bin/python -m pip install --quiet --upgrade "pip>=24"
	$(PY) .ci/floors.py serve > $(FLOORS_VENV)/floors.txt
	$(PY) .ci/floors.py serve --requirements > $(FLOORS_VENV)/requirements.txt
	$(FLOORS_VENV)/bin/python -m pip install --quiet -c $(FLOORS_VENV)/floors.txt -r $(FLOORS_VENV)/requirements.txt \
	  "pytest>=8" "pytest-timeout>=2.3"
	$(FLOORS_VENV)/bin/python -m pip freeze > $(FLOORS_VENV)/installed.txt
	@grep -iE '^(fastapi|starlette|pydantic-settings|onnxruntime|eclipse-zenoh|numpy|uvicorn)==' $(FLOORS_VENV)/installed.txt
	$(FLOORS_VENV)/bin/python -m pytest -q -p no:cacheprovider $(FLOORS_TESTS)
