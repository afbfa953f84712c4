# mjx_loco: every target creates .venv and installs on first use.
SHELL := /bin/bash
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-test
# On a host whose python already has the stack (e.g. the offline CUDA box, see
# README "Running on a GPU"), `make ... SYSTEM_PYTHON=1` skips the venv.
ifdef SYSTEM_PYTHON
PY     := python3
STAMP  :=
endif

# Overridable knobs, e.g. `make train-vae PRESET=paper LATENT=16 RUN=runs/vae16`
PRESET ?= default
LATENT ?=
RUN    ?=
ARGS   ?=
GROUP  ?=
DOCS   ?=

.PHONY: install test train-vae ablate-vae bench bench-qp bench-vae clean help walk-demo video bench-env install-osmesa

help:
	@echo "make test | train-vae [PRESET=default|smoke|paper] [LATENT=m] [RUN=dir] | ablate-vae [PRESET=..] [RUN=dir]"
	@echo "     walk-demo [PRESET=smoke|full] [RUN=dir] | video [RUN=dir] | bench (= bench-qp bench-vae bench-env)"
	@echo "     any target: ARGS='extra flags', SYSTEM_PYTHON=1 to use python3 instead of .venv"

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $@

install: $(STAMP)

# pytest exits 5 when it collects nothing: that is not a failure of the code.
test: $(STAMP)
	@set +e; $(PY) -m pytest $(ARGS); rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 0; fi; exit $$rc

train-vae: $(STAMP)
	$(PY) -m mjx_loco.vae.main --preset $(PRESET) $(if $(LATENT),--latent $(LATENT)) $(if $(RUN),--run $(RUN)) $(ARGS)

ablate-vae: $(STAMP)
	$(PY) -m mjx_loco.vae.ablation --preset $(PRESET) $(if $(RUN),--run $(RUN)) $(if $(GROUP),--group $(GROUP)) $(if $(DOCS),--docs $(DOCS)) $(ARGS)

bench-qp: $(STAMP)
	$(PY) -m mjx_loco.bench.qp $(ARGS)

bench-vae: $(STAMP)
	$(PY) -m mjx_loco.bench.vae $(ARGS)

bench: bench-qp bench-vae bench-env

clean:
	rm -rf runs/smoke* .pytest_cache

# ---- env / walking / rendering targets (env developer; appended, see docs/HELPERS.md) ----
# make walk-demo [PRESET=smoke|full] [RUN=dir]   (PRESET's global default maps to smoke)
walk-demo: $(STAMP)
	$(PY) -m mjx_loco.walk_demo --preset $(if $(filter default,$(PRESET)),smoke,$(PRESET)) $(if $(RUN),--run $(RUN)) $(ARGS)

# make video [RUN=dir] [ARGS="--family hills"]: MP4 + docs/walk_strip.png. video.py picks the GL backend
# itself (MUJOCO_GL if set, else egl, then osmesa) and says what to install when none works;
# Unless MUJOCO_GL=egl, it first installs Debian's libosmesa6 when missing (`make install-osmesa`).
video: $(STAMP)
	@if [ "$${MUJOCO_GL:-}" != egl ]; then $(MAKE) -s install-osmesa; fi
	$(PY) -m mjx_loco.video --force --strip docs/walk_strip.png $(if $(RUN),--out $(RUN)) $(ARGS)

install-osmesa:
	@dpkg -s libosmesa6 >/dev/null 2>&1 || (apt-get update && apt-get install -y libosmesa6)

# make bench-env [ARGS="--quick"]: controlled env vs bare MJX physics at 1024/4096/8192 envs
bench-env: $(STAMP)
	$(PY) -m mjx_loco.bench.env $(ARGS)
