# parlbm: the two commands of the README, plus the slow validations and the benchmark.
# Each target does the whole set-up first when it is missing (tools/setup.sh, idempotent).
RANKS ?= 2
PY = .venv/bin/python
MPIEXEC = .venv/bin/mpiexec
CORES := $(shell nproc)
THREADS := $(shell r=$$(( $(CORES) / $(RANKS) )); [ $$r -lt 1 ] && r=1; echo $$r)
DEMO_SCENE ?= jobs/scenes/debris_flow_barrier.toml
OUT ?= runs/demo

.PHONY: setup demo test test-slow bench bench-dem bench-io clean

setup:
	@tools/setup.sh

demo: setup
	NUMBA_NUM_THREADS=$(THREADS) MPIEXEC_TIMEOUT=3600 $(MPIEXEC) -n $(RANKS) $(PY) -m parlbm run $(DEMO_SCENE) --out $(OUT)

test:
	@tools/run_tests.sh fast

test-slow:
	@tools/run_tests.sh slow

bench: setup
	$(PY) -m parlbm bench

bench-dem: setup
	$(PY) -m parlbm.bench_dem

# snapshot write MB/s of a 256^3 field set, 1 and 2 ranks, collective vs independent, gzip
bench-io: setup
	$(PY) -m parlbm bench io

clean:
	rm -rf runs bench-results .pytest_cache
