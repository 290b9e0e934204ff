# xneuron: every target installs what it needs into .venv first.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO   := runs/demo
# torch's CPU wheels: PyTorch's own index where it is reached; pip's other sources (PyPI, local wheels) are
# still searched, so a machine that reaches only PyPI and has the CPU wheel on disk takes that one.
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu
export SDL_VIDEODRIVER ?= dummy

.PHONY: install test test-slow test-all test-other-cpu demo reproduce reproduce-smoke precise-edits train-driver train-halfcheetah train-walker2d train-ant train-ant-bodyframe train-ant-mirror train-ant-mirror-buffer train-ant-mirror-es train-halfcheetah-wide clean

$(STAMP): pyproject.toml requirements.lock
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first, pinned to the CPU build (a plain `torch` from PyPI is a multi-GB CUDA build): from TORCH_INDEX,
	# falling back at once to the default sources where that index cannot be reached
	$(BIN)/pip install --quiet --timeout 10 --retries 0 --index-url $(TORCH_INDEX) torch==2.13.0 || $(BIN)/pip install --quiet torch==2.13.0
	# everything else at the versions the tests last passed with (requirements.lock, from `pip freeze`)
	$(BIN)/pip install --quiet -c requirements.lock -e '.[dev,box2d]'
	touch $(STAMP)

install: $(STAMP)

# make test: what a contributor runs on every change (about 4 min on 2 cores). make test-all: that, then the slow
# end-to-end runs (kill storms, interrupts, videos, training smoke, Dask over TLS). make test-other-cpu: make test
# again under another CPU's floating-point draw (MKL's conditional-numerical-reproducibility mode, which rounds
# torch's matmuls otherwise, and a 1e-12 nudge of every MuJoCo start): no test may pin a trajectory's outcome.
test: $(STAMP)
	$(BIN)/pytest -q -ra -m "not slow"

test-slow: $(STAMP)
	$(BIN)/pytest -q -ra -m slow

test-all: test test-slow

test-other-cpu: $(STAMP)
	MKL_CBWR=COMPATIBLE XNEURON_NUDGE=1e-12 $(BIN)/pytest -q -ra -m "not slow"

# All five steps on metadrive-like with the bundled policy, small sizes. Rerunning is a cache hit.
demo: $(STAMP)
	$(BIN)/xneuron rollout --env metadrive-like --policy metadrive-like --episodes 4 --steps 120 --seed 0 --store $(DEMO)
	$(BIN)/xneuron intervene --store $(DEMO) --window 1 --repeats 4
	$(BIN)/xneuron interpret --store $(DEMO) --top 8
	$(BIN)/xneuron locate --store $(DEMO) --target examples/targets/turn_left.yaml --top 5
	$(BIN)/xneuron edit --store $(DEMO) --target examples/targets/turn_left.yaml
	$(BIN)/xneuron report --store $(DEMO) --out runs/demo-report.html
	$(BIN)/xneuron commands --store $(DEMO) --from-edits turn_left --out $(DEMO).commands.yaml
	$(BIN)/xneuron play --policy metadrive-like --commands $(DEMO).commands.yaml --script examples/scripts/left-50-60.yaml --steps 100 --record $(DEMO).plays/left-50-60.json

# The paper's comparisons (docs/evaluate.md) regenerated into docs/results.md, with plots in docs/img/results.
# pd-sac-ant.yaml needs ../shared (the Policy Dissection policies). A rerun is a cache hit; --update recomputes
# just the results whose settings changed.
SUITES := examples/evaluate/metadrive-like.yaml examples/evaluate/ant-forward.yaml examples/evaluate/ant-bodyframe.yaml examples/evaluate/ant-mirror.yaml examples/evaluate/pd-sac-ant.yaml
# JOBS suites run at once, each in its own process (the tables are the same; docs/performance.md has the times).
JOBS ?= 2
reproduce: $(STAMP)
	$(BIN)/xneuron evaluate $(SUITES) --out-dir runs/reproduce --update --jobs $(JOBS) --markdown docs/results.md --preamble docs/results-notes.md

# The same suites at reduced sizes, as a batch: fails unless every table of every suite fills.
reproduce-smoke: $(STAMP)
	$(BIN)/xneuron evaluate $(SUITES) --out-dir runs/reproduce --smoke --markdown runs/reproduce/smoke.md --check

# The precise-edits table: the edit search on every bundled and external policy (needs ../shared for the latter).
precise-edits: $(STAMP)
	$(BIN)/python -m xneuron_cli.cli.precise_edits examples/precision.yaml --out runs/precision --markdown docs/precise-edits.md

# Reproduces the bundled driving policy (docs/policies.md has the measured figures).
train-driver: $(STAMP)
	$(BIN)/python -m xneuron_cli.cli.train_driver --steps 500000 --seed 0 --out xneuron_cli/policies/data/metadrive-like.zip --eval-episodes 20

# The locomotion zoo (docs/policies.md has the measured figures and which quality targets are met).
# Each writes the best actor by evaluation return to policies/data as it trains; Ctrl-C (or SIGTERM) stops
# it cleanly, evaluating the best one and keeping a full checkpoint that `--resume` continues from.
TRAIN := $(BIN)/xneuron train --algo sac --steps 1000000 --seed 0 --eval-every 10000 --eval-episodes 5
train-halfcheetah: $(STAMP)
	$(TRAIN) --env gym:HalfCheetah-v5 --out xneuron_cli/policies/data/halfcheetah-forward.zip --checkpoints runs/checkpoints/halfcheetah

train-walker2d: $(STAMP)
	$(TRAIN) --env gym:Walker2d-v5 --out xneuron_cli/policies/data/walker2d-forward.zip --checkpoints runs/checkpoints/walker2d

train-ant: $(STAMP)
	$(TRAIN) --env gym:Ant-v5 --out xneuron_cli/policies/data/ant-forward.zip --checkpoints runs/checkpoints/ant

# The body-frame walk-forward Ant (xneuron_cli/envs/mujoco/ant_bodyframe.py): it cannot see which way it faces. It was
# trained in three phases (docs/policies.md says why), each resumed from the last one's model without its replay
# buffer, since the reward changed between them; the steps are where each phase was stopped.
AB := runs/checkpoints/ant-bodyframe
TRAIN_AB := $(BIN)/xneuron train --algo sac --seed 0 --eval-every 10000 --eval-episodes 5 --env gym:xneuron/AntBodyFrame-v0
train-ant-bodyframe: $(STAMP)
	$(TRAIN_AB) --env-kwargs '{"heading_reward": "current", "yaw_rate_cost_weight": 0.25}' --steps 101637 --out runs/ant-bodyframe-1.zip --checkpoints $(AB)-1
	mkdir -p $(AB)-1-model && cp $(AB)-1/last.zip $(AB)-1-model/
	$(TRAIN_AB) --env-kwargs '{"heading_reward": "current", "straight_weight": 0.5}' --steps 95139 --resume $(AB)-1-model --out runs/ant-bodyframe-2.zip --checkpoints $(AB)-2
	mkdir -p $(AB)-2-model && cp $(AB)-2/last.zip $(AB)-2-model/
	$(TRAIN_AB) --steps 241931 --resume $(AB)-2-model --out xneuron_cli/policies/data/ant-bodyframe.zip --checkpoints $(AB)

# The mirror-equivariant body-frame Ant (xneuron_cli/training/mirror.py): every neuron has a twin with the mirrored
# effect, so it can be steered both ways (docs/policies.md). One phase, the env's default reward; Ctrl-C or SIGTERM
# stops it cleanly and the same target continues it: from this machine's checkpoint (model and replay buffer,
# runs/checkpoints/NAME) where there is one, else from the weights-only one committed at the last stop
# (checkpoints/NAME/last.zip: actor, critics and optimisers, no buffer), else from scratch. --steps counts the
# steps of this run, on top of the checkpoint's.
resume_of = $(if $(wildcard runs/checkpoints/$(1)/last.zip),--resume runs/checkpoints/$(1),$(if $(wildcard checkpoints/$(1)/last.zip),--resume checkpoints/$(1)))

train-ant-mirror: $(STAMP)
	$(TRAIN_AB) --mirror --steps 1000000 --checkpoint-every 20000 $(call resume_of,ant-mirror) --out xneuron_cli/policies/data/ant-mirror.zip --checkpoints runs/checkpoints/ant-mirror

train-ant-mirror-buffer: $(STAMP)
	$(TRAIN_AB) --mirror-buffer --steps 1000000 --checkpoint-every 20000 $(call resume_of,ant-mirror-buffer) --out xneuron_cli/policies/data/ant-mirror-buffer.zip --checkpoints runs/checkpoints/ant-mirror-buffer

# The mirror student searched by evolution strategies for the first checkpoint (scripts/es_straight.py; it finds an
# arc through it, not a straight walk: docs/distill-notes.md, "How the walks spread"): 60
# generations of 48 seeds from checkpoints/ant-mirror-distilled.zip (75-110 s a generation here beside another
# job); the best centre by validation score is written to checkpoints/ant-mirror-es.zip (by episodes reached, to
# checkpoints/ant-mirror-es-reached.zip). SIGTERM stops it at the end of a generation; rerunning the target
# resumes from its state in runs/checkpoints.
train-ant-mirror-es: $(STAMP)
	PYTHONPATH=. OMP_NUM_THREADS=1 $(BIN)/python scripts/es_straight.py --generations 60 --seeds 48 --lr 0.004 --resume --out checkpoints/ant-mirror-es.zip --state runs/checkpoints/ant-mirror-es.npz

# The same search paying for the turn as well (--drift 2 over 60 steps, 300-step episodes; docs/distill-notes.md,
# "G and H"): 80 generations from checkpoints/ant-mirror-distilled.zip (about 1 min a generation here, alone); the
# best centre by validation score goes to checkpoints/ant-mirror-es-drift.zip. Resumes like train-ant-mirror-es.
train-ant-mirror-es-drift: $(STAMP)
	PYTHONPATH=. OMP_NUM_THREADS=1 $(BIN)/python scripts/es_straight.py --init checkpoints/ant-mirror-distilled.zip --drift 2 --window 60 --steps 300 --generations 80 --seeds 48 --lr 0.004 --resume --out checkpoints/ant-mirror-es-drift.zip --state runs/checkpoints/ant-mirror-es-drift.npz

# A wide walker (2x1024 actor, 2048 neurons; critics 2x256) for screening neurons before branching them
# (docs/performance.md). Resumes like the mirror Ants. checkpoints/halfcheetah-wide.zip is its best actor when it was
# stopped at 69,839 steps (docs/policies.md, "The wide walker").
train-halfcheetah-wide: $(STAMP)
	$(BIN)/xneuron train --algo sac --seed 0 --eval-every 10000 --eval-episodes 5 --env gym:HalfCheetah-v5 --width 1024 --steps 300000 --checkpoint-every 10000 $(call resume_of,halfcheetah-wide) --out xneuron_cli/policies/data/halfcheetah-wide.zip --checkpoints runs/checkpoints/halfcheetah-wide

clean:
	rm -rf $(DEMO) $(DEMO).commands.yaml $(DEMO).plays runs/reproduce .pytest_cache
