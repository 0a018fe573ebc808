# make demo   -- set up (if needed) and run the built-in default job
# make test   -- set up (if needed), lint, and run the whole suite on 1, 2 and 3 ranks
# make lint   -- ruff check . (the ruff pinned by scripts/setup.sh; the first part of make test)
# make test-fast -- the suite without the tests marked slow, serially (development; about 2 min)
# make test-nojit -- the whole suite serially with numba off (GRANMPI_JIT=0: every kernel's numpy twin;
#                about 40 min, so not in make test)
# make test-nojit-subset -- the kernels' tests and those of their direct users with numba off
#                (about 3 min; part of make test)
# make docs   -- regenerate docs/options.md, the tables of docs/jobs.md and docs/campaign-cost.md,
#                jobs/campaign-*.sh from the code (scripts/gen_docs.py)
# make mini-campaign -- the paper's protocol at N = 1000..64000 on one machine, figures
# make stressed-campaign -- the same packings in the stressed limit (K), figures overlaid
#                on the mini campaign's where out/mini/summary.h5 exists
PY      := .venv/bin/python
export OMPI_ALLOW_RUN_AS_ROOT := 1
export OMPI_ALLOW_RUN_AS_ROOT_CONFIRM := 1
export OMP_NUM_THREADS := 1
MPIRUN  := mpirun --oversubscribe
DEMO_RANKS ?= 2

.PHONY: setup demo lint test test-fast test-nojit test-nojit-subset test-serial test-mpi2 test-mpi3 bench clean mini-campaign stressed-campaign docs

setup:
	@bash scripts/setup.sh

demo: setup
	@mkdir -p out
	$(MPIRUN) -n $(DEMO_RANKS) $(PY) -m granmpi run jobs/demo.toml --output-dir out --force
	$(PY) analysis/packing_report.py out/demo.h5
	$(PY) analysis/md_report.py out/demo.h5
	$(PY) analysis/paper_figures.py out/demo.h5 --out out/figures

test: setup
	$(MAKE) --no-print-directory lint test-serial test-mpi2 test-mpi3 test-nojit-subset

lint:
	.venv/bin/ruff check .

PYTEST  := $(PY) -m pytest -q --color=no -p no:cacheprovider
RANK0   := scripts/rank0-output.sh

test-serial:
	$(PYTEST) tests

test-fast: setup
	$(PYTEST) -m "not slow" tests

NOJIT_SUBSET := tests/test_kernels.py tests/test_noise.py tests/test_contacts.py \
                tests/test_parallel.py tests/test_nonlinear.py tests/test_packing.py

test-nojit: setup
	GRANMPI_JIT=0 $(PYTEST) tests

test-nojit-subset:
	GRANMPI_JIT=0 $(PYTEST) $(NOJIT_SUBSET)

test-mpi2:
	$(MPIRUN) -n 2 $(RANK0) $(PYTEST) tests

test-mpi3:
	$(MPIRUN) -n 3 $(RANK0) $(PYTEST) -m invariance tests

mini-campaign: setup
	bash jobs/mini/campaign.sh out/mini

stressed-campaign: setup
	bash jobs/stressed/campaign.sh out/stressed

docs:
	$(PY) scripts/gen_docs.py

bench: setup
	$(PY) benchmarks/bench_packing.py

clean:
	rm -rf out .pytest_cache
