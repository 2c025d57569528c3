# ptp: every command sets itself up; `make demo` and `make test` work on a fresh clone.
PY := .venv/bin/python
STAMP := .venv/.installed-$(shell cat requirements.txt requirements-dev.txt constraints.txt | cksum | cut -d' ' -f1)
export MPLBACKEND := Agg
export PYTHONUNBUFFERED := 1

.PHONY: install constraints test e2e demo bench proto compose lint dataset train-decoder decoder-data-curve eval-decoder scenarios clean

install: $(STAMP)

$(STAMP): requirements.txt requirements-dev.txt constraints.txt pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install -q -r requirements-dev.txt -c constraints.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	rm -f .venv/.installed-*
	touch $@

# The versions of everything the requirements install, dependencies of dependencies too, resolved
# afresh in a throwaway venv (the old constraints would refuse a changed pin), for the next install.
CONSTRAINTS_HEADER_1 := \# Every package the venv holds, at the version CI and the image were tested with (make constraints).
CONSTRAINTS_HEADER_2 := \# torch is pinned in requirements.txt (its CPU build's local version differs by source).
# Where pip finds no CPU wheel of torch it takes the CUDA build, whose nvidia-* and triton
# packages the CPU build never installs: they are left out with torch.
constraints:
	tmp=$$(mktemp -d) && python3 -m venv $$tmp/venv \
	&& $$tmp/venv/bin/python -m pip install -q -r requirements-dev.txt \
	&& { echo "$(CONSTRAINTS_HEADER_1)"; echo "$(CONSTRAINTS_HEADER_2)"; \
	     $$tmp/venv/bin/python -m pip freeze --all | grep -Ev '^(torch|triton|nvidia-[a-z0-9-]+)=='; } > constraints.txt.new \
	&& mv constraints.txt.new constraints.txt; rm -rf $$tmp

test: install
	$(PY) -m pytest -q

e2e: install
	$(PY) -m pytest -q -m "slow or e2e"

DEMO_ARGS ?=
demo: install
	$(PY) -m evaluation.mission_demo $(DEMO_ARGS)

bench: install
	$(PY) -m bench.run_all

proto: install
	$(PY) -m proto.export_schema

compose: install
	$(PY) -m shared.compose_file

lint: install
	$(PY) -m ruff check .
	$(PY) -m ruff format --check proto shared

# The decoder's data, training and report. The defaults are a smaller run than the shipped checkpoints,
# whose model cards (models/decoder/*.md) give the commands that made them (11 sim-hours, resumed runs,
# lr 1e-4 at the end); paper scale is DATASET_HOURS="--train-hours 18.3 --val-hours 1 --test-hours 5"
# (about 2 wall-hours here) and TRAIN_FLAGS="--stride 1 --val-stride 1 --patience 100" (100 epochs
# over every window; train.py's stride 10 makes an epoch one window in ten, and its patience 8, or this
# Makefile's 6, stops early).
DATASET_HOURS ?= --train-hours 3.5 --val-hours 0.5 --test-hours 1
TRAIN_FLAGS ?= --stride 10 --val-stride 10 --patience 6 --max-minutes 38
dataset: install
	$(PY) -m services.simulator.dataset_recorder --out data/decoder_dataset $(DATASET_HOURS) --workers 2

train-decoder: install
	for m in friction stiffness baseline; do $(PY) -m services.decoder.train --model $$m $(TRAIN_FLAGS) || exit 1; done

decoder-data-curve: install
	$(PY) -m services.decoder.data_curve --hours 0.33 1.0 --max-minutes 6 --stride 5

eval-decoder: install
	$(PY) -m services.decoder.evaluate

scenarios: install
	$(PY) -m services.simulator.render_scenarios --out runs/scenarios

clean:
	rm -rf runs var .pytest_cache
