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

.PHONY: install test train-vae ablate-vae bench bench-qp bench-vae clean help walk-demo video bench-env

help:
	@echo "make test | train-vae [PRESET=default|smoke|paper] [LATENT=m] [RUN=dir] | ablate-vae | bench-qp | bench-vae"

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
	$(PY) -m mjx_loco.vae.ablation --preset $(PRESET) $(if $(RUN),--run $(RUN)) $(ARGS)

bench-qp: $(STAMP)
	$(PY) -m mjx_loco.bench.qp $(ARGS)

bench-vae: $(STAMP)
	$(PY) -m mjx_loco.bench.vae $(ARGS)

bench: bench-qp bench-vae

clean:
	rm -rf runs/smoke* .pytest_cache

# ---- env / walking / rendering targets (env developer; appended, see docs/HELPERS.md) ----
# make walk-demo [PRESET=smoke|full] [RUN=dir]   (PRESET's global default maps to smoke)
walk-demo: $(STAMP)
	$(PY) -m mjx_loco.walk_demo --preset $(if $(filter default,$(PRESET)),smoke,$(PRESET)) $(if $(RUN),--run $(RUN)) $(ARGS)

# make video [RUN=dir] [ARGS="--family hills"]: MP4 + docs/walk_strip.png. MUJOCO_GL=egl on a GPU host;
# otherwise OSMesa, installing Debian's libosmesa6 when it is missing.
video: $(STAMP)
	@if [ "$${MUJOCO_GL:-osmesa}" = osmesa ] && ! dpkg -s libosmesa6 >/dev/null 2>&1; then \
		apt-get update && apt-get install -y libosmesa6; fi
	MUJOCO_GL=$${MUJOCO_GL:-osmesa} $(PY) -m mjx_loco.video --force --strip docs/walk_strip.png $(if $(RUN),--out $(RUN)) $(ARGS)

# make bench-env [ARGS="--quick"]: controlled env vs bare MJX physics at 1024/4096/8192 envs
bench-env: $(STAMP)
	$(PY) -m mjx_loco.bench.env $(ARGS)
