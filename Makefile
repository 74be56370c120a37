# Quick start: `make demo` and `make test`. Both create .venv on first use; `make docs` builds
# the documentation site.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
# A CPU wheel of torch 2.13.0 is available here; a bare `torch` would pull a multi-GB CUDA build.
TORCH := torch==2.13.0

.PHONY: demo test test-all docs bench venv clean distributed ray-two-nodes mutation

$(VENV)/.created:
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	touch $@

# The install builds the package's C extensions (setup.py: the env's plant loop and the MPC
# agents' pre-solve stage): it needs a C compiler.
$(VENV)/.installed: $(VENV)/.created pyproject.toml setup.py fbmpc_gym/envs/_step.c fbmpc_gym/agents/_presolve.c fbmpc_gym/_layout.h
	$(PIP) install --quiet -e .
	touch $@

# The docs extra too: the suite builds the documentation site (tests/test_docs.py).
$(VENV)/.installed-test: $(VENV)/.installed
	$(PIP) install --quiet $(TORCH)
	$(PIP) install --quiet -e ".[test,docs]" $(TORCH)  # rl_zoo3 and SB3 keep the CPU torch
	touch $@

venv: $(VENV)/.installed

# `fbmpc study --backend ray` (the 'distributed' extra: Ray).
$(VENV)/.installed-distributed: $(VENV)/.installed
	$(PIP) install --quiet -e ".[distributed]"
	touch $@

distributed: $(VENV)/.installed-distributed

# A head and a worker node on loopback addresses, a 12-run study across them, both stopped.
ray-two-nodes: $(VENV)/.installed-distributed
	$(PY) benchmarks/ray_two_nodes.py

# The short comparison: classical, torque and force MPC, tilt +4°, seed 0,
# PID on; prints the table, writes results/demo/. Needs only the base install (no video/test extras).
# DEMO_ARGS, e.g. DEMO_ARGS="--duration 4 --workers 1", is passed to examples/demo.py.
demo: $(VENV)/.installed
	$(PY) examples/demo.py $(DEMO_ARGS)

# One pytest worker per core of a 2-core CI machine (pytest-xdist; worksteal balances the long
# tests). TEST_WORKERS=0 runs the suite in this process.
TEST_WORKERS ?= 2
test: $(VENV)/.installed-test
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist worksteal

# The default suite and the slow tier (@pytest.mark.slow: full grids, every Ray and Ctrl-C
# variant, many-episode comparisons).
test-all: $(VENV)/.installed-test
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist worksteal -m "slow or not slow"

# The documentation site (Sphinx, furo, MyST Markdown) into docs/_build/html, warnings as
# errors. The API reference imports every module, so it needs the test install (SB3, Ray).
docs: $(VENV)/.installed-test
	$(PY) -m sphinx -b html -W --keep-going -q -j auto docs docs/_build/html

# Mutation testing (mutmut 3, in the test extra; [tool.mutmut] in pyproject.toml), never part of
# `make test`. One module at a time on one core (2 to 8 min each on the shared 2-core
# machine); a repeated run reuses mutants/. `make mutation MODULES=metrics` runs one;
# docs/mutation.md gives the scores and why each surviving mutant is equivalent.
MODULES ?= metrics tables task estimation reach mpc
mutation: $(VENV)/.installed-test
	set -e; for m in $(MODULES); do \
	    echo "mutmut: $$m"; \
	    $(VENV)/bin/mutmut run --max-children 1 $$($(PY) tests/mutation_scores.py --patterns $$m) \
	        > mutants-$$m.log 2>&1 || { tail -20 mutants-$$m.log; exit 1; }; \
	done
	$(PY) tests/mutation_scores.py $(MODULES)

# Benchmark oracle: Crocoddyl + mim_solvers in their own venv, never a runtime
# dependency. crocoddyl 3.2.1 is built against pin 4.0.0 and breaks with the pin 4.1 of .venv.
# The oracle compiles benchmarks/oracle_models.cpp (g++, Eigen's headers from cmeel-eigen) so
# that its OCP is ours exactly; the self-check builds it, compares the dynamics with Pinocchio
# and every model's derivatives with finite differences, and solves a tiny problem.
BENCH_VENV := .venv-bench
BENCH_PY := $(BENCH_VENV)/bin/python
BENCH_ORACLE := crocoddyl==3.2.1 mim-solvers==0.3.0 pin==4.0.0 cmeel-eigen==3.4.1 numpy

# (re-run when the package list or the compiled models change)
$(BENCH_VENV)/.installed: Makefile benchmarks/oracle_models.cpp
	$(PYTHON) -m venv $(BENCH_VENV)
	$(BENCH_PY) -m pip install --quiet --upgrade pip
	$(BENCH_PY) -m pip install --quiet $(BENCH_ORACLE)
	$(BENCH_PY) benchmarks/crocoddyl_reference.py --self-check
	touch $@

# `make bench ROBOT=ur5`: the solve times on another registered arm (no Crocoddyl oracle: it
# models the iiwa only, so its venv is not built).
# --casadi: the CasADi oracles on every formulation's recorded solves (benchmarks/casadi_oracles.py:
# FATROP, sqpmethod + HPIPM, from our OCP; casadi is a runtime dependency). Their compiled
# libraries are cached beside our solver's; the first run compiles them (about a minute per
# formulation).
ROBOT ?= iiwa14
ifeq ($(ROBOT),iiwa14)
bench: $(VENV)/.installed $(BENCH_VENV)/.installed
	$(PY) benchmarks/env_speed.py
	$(PY) benchmarks/mpc_solve.py --casadi
else
bench: $(VENV)/.installed
	$(PY) benchmarks/mpc_solve.py --robot $(ROBOT) --no-crocoddyl --casadi
endif

clean:
	rm -rf $(VENV) build *.egg-info docs/_build fbmpc_gym/envs/_step*.so fbmpc_gym/agents/_presolve*.so
