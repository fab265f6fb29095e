# Entry points. Every target creates .venv and installs the project on first use.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export XLA_FLAGS ?= --xla_force_host_platform_device_count=2

.PHONY: install test lint bench bench-env bench-train bench-costs gif exp-list exp-pursuit exp-queue exp-tiger exp-surround exp-findwater \
	exp-hole exp-takeout exp-intersection exp-swarm clean

$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null 2>&1 || { echo "need $(PY) (set PY=...)"; exit 1; }
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .

bench: bench-env bench-train bench-costs

bench-env: $(STAMP)
	$(BIN)/python -m benchmarks.bench_env

# BENCH_ARGS, e.g. "--jaxmarl-repo /path/to/JaxMARL --quick" (part b needs a checkout of FLAIROx/JaxMARL), go to
# both modules; PPO_ARGS only to bench_ppo (IPPO), e.g. "--torsos cnn,mlp --seeds 2" (python -m benchmarks.bench_ppo -h)
bench-train: $(STAMP)
	$(BIN)/python -c "import jaxmarl, hydra, omegaconf, six, distrax" 2>/dev/null || $(BIN)/pip install -q -e ".[bench]"
	$(BIN)/python -m benchmarks.bench_train $(BENCH_ARGS)
	$(BIN)/python -m benchmarks.bench_ppo $(BENCH_ARGS) $(PPO_ARGS)

# where one update of each learner spends its time: FLOPs and bytes against the measured peaks, top XLA ops
bench-costs: $(STAMP)
	$(BIN)/python -m benchmarks.bench_costs

gif: $(STAMP)
	$(BIN)/python -m envs_jax.render pursuit --out pursuit.gif

# Every paper table is a declared experiment (python -m jaxmarl_lab exp list); make exp-NAME runs one at its
# full profile, FAST=1 at its fast one: exp-pursuit (Table II of the GCTDE-UDAN paper), exp-queue (its
# Fig. 5(b)), exp-tiger (Fig. 5(c)), exp-surround (Table V, Fig. 7), exp-findwater (Table VI, Fig. 8),
# exp-hole (the hole paper's Figs. 4-7), exp-takeout (the takeout paper's Table 2), exp-intersection (the
# intersection paper's Table 4), exp-swarm (the swarm-fighting paper's Figs. 4-5).
# EXP_ARGS, e.g. "--algos qmix,udan --seeds 4 --out /tmp/pursuit" (python -m jaxmarl_lab exp run NAME --help)
exp-list: $(STAMP)
	$(BIN)/python -m jaxmarl_lab exp list

EXPERIMENTS := pursuit queue tiger surround findwater hole takeout intersection swarm
$(addprefix exp-,$(EXPERIMENTS)): exp-%: $(STAMP)
	$(BIN)/python -m jaxmarl_lab exp run $* $(if $(FAST),--profile fast,) $(EXP_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache
