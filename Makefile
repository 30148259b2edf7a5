# The single entry point for people and CI. `make help` lists the targets.
# VENV and CARGO_TARGET_DIR may be overridden (CI keeps both in a cache outside the clone).

VENV ?= .venv
PYTHON ?= python3
BIN := $(VENV)/bin
OUT ?= out
APERTURES := coded open pinhole

MODEL_RUN ?= runs/asternet-lite
MODEL ?= models/asternet-lite.onnx

# The onboard runtime: its cargo features, its binaries, and the ONNX Runtime library the
# PyPI wheel ships (found after `install`, hence `=`, evaluated when used).
TARGET_DIR := $(or $(CARGO_TARGET_DIR),target)
ONBOARD_FEATURES ?= onboard,v4l2,tls
ONBOARD := $(TARGET_DIR)/debug/asternav-onboard
ONBOARD_RELEASE := $(TARGET_DIR)/release/asternav-onboard
SIM := $(TARGET_DIR)/debug/asternav-sim
FLIGHT_RUNS ?= 5
ORT_LIB = $(abspath $(shell ls $(VENV)/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so.* 2>/dev/null | tail -n 1))

.PHONY: help install system-deps run banks preview evaluate onboard onboard-release fly flight \
	flight-table figures dataset bench bench-onboard soak model aperture-study fig8 fuzz test \
	test-rust test-python lint

help: ## list the targets
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | awk -F':.*## ' '{printf "  %-12s %s\n", $$1, $$2}'

install: system-deps ## create the virtual environment and build and install asternav (Rust extension included)
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check "maturin>=1.16,<2"
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-build-isolation -e '.[dev,train]'

system-deps: ## Debian packages the build needs (libclang-dev, for the V4L2 bindings)
	@sh deploy/system-deps.sh

run: install banks preview evaluate fly flight ## install, then run the main job on its defaults

banks: ## simulate the default coded, open and pinhole banks and draw their contact sheets
	@for aperture in $(APERTURES); do \
		$(BIN)/asternav bank simulate --aperture $$aperture --out $(OUT)/banks/$$aperture \
			--overwrite --sheet $(OUT)/banks/$$aperture.png || exit 1; \
	done

preview: ## a PNG grid of synthetic training samples from the coded bank
	$(BIN)/asternav generate --bank $(OUT)/banks/coded --preview $(OUT)/synth-preview.png

evaluate: ## evaluate the shipped AsterNet-lite on held-out frames of the coded bank, report in out/eval
	$(BIN)/asternav eval --model $(MODEL) --bank $(OUT)/banks/coded --count 64 --quiet \
		--json $(OUT)/eval/asternet-lite.json --report $(OUT)/eval

onboard: install ## build the onboard runtime, asternav-onboard, and the simulator, asternav-sim (debug profile, as the tests use them)
	cargo build -p asternav-core --features $(ONBOARD_FEATURES) --bin asternav-onboard --bin asternav-sim --locked

onboard-release: install ## build asternav-onboard optimised (benchmarks; deploy/README.md for the Jetson)
	cargo build --release -p asternav-core --features $(ONBOARD_FEATURES) --bin asternav-onboard --locked

fly: onboard ## the onboard loop on config/onboard.toml for 15 s against a simulated autopilot; out/onboard
	$(BIN)/python py/bench/onboard_latency.py --binary $(ONBOARD) --seconds 15 --out $(OUT)/onboard

flight: onboard ## closed-loop flights of the four preset scenes with the shipped model (FLIGHT_RUNS each); out/flight
	ASTERNAV_SIM=$(SIM) $(BIN)/asternav eval flight --scene all --runs $(FLIGHT_RUNS) --seed 0 \
		--json $(OUT)/flight/summary.json --report $(OUT)/flight

flight-table: onboard ## Table I as the issue measures it: 30 flights per scene, AsterNet, DoG and true depth; out/flight-table
	ASTERNAV_SIM=$(SIM) $(BIN)/asternav eval flight --scene all --runs 30 --seed 0 --backend asternet \
		--json $(OUT)/flight-table/asternet.json --report $(OUT)/flight-table/asternet
	ASTERNAV_SIM=$(SIM) $(BIN)/asternav eval flight --scene all --runs 30 --seed 0 --backend dog \
		--json $(OUT)/flight-table/dog.json --report $(OUT)/flight-table/dog
	ASTERNAV_SIM=$(SIM) $(BIN)/asternav eval flight --scene all --runs 30 --seed 0 --true-depth \
		--json $(OUT)/flight-table/true-depth.json --report $(OUT)/flight-table/true-depth

dataset: install ## a 1,000-sample synthetic dataset from the coded bank, in out/data/synth-1k
	@test -f $(OUT)/banks/coded/bank.json || $(BIN)/asternav bank simulate --aperture coded --out $(OUT)/banks/coded
	$(BIN)/asternav generate --bank $(OUT)/banks/coded --count 1000 --out $(OUT)/data/synth-1k

bench: install ## benchmarks: generator vs NumPy Eq. 3, classical path vs OpenCV, AsterNet in ONNX Runtime
	$(BIN)/python py/bench/synth_vs_numpy.py --json $(OUT)/bench/synth.json
	$(BIN)/python py/bench/bench_classic.py
	$(BIN)/python py/bench/asternet_inference.py --json $(OUT)/bench/asternet_inference.json

bench-onboard: onboard-release ## frame-to-setpoint latency, loop overhead and sustained rate of the release runtime
	$(BIN)/python py/bench/onboard_latency.py --binary $(ONBOARD_RELEASE) --seconds 30 --out $(OUT)/bench/onboard
	$(BIN)/python py/bench/onboard_latency.py --binary $(ONBOARD_RELEASE) --seconds 30 --camera-rate-hz 200 \
		--out $(OUT)/bench/onboard-saturated

SOAK_MINUTES ?= 30

soak: onboard ## SOAK_MINUTES (30) of SITL flight with the runtime in the loop: RSS, missed ticks, p99 over time; out/soak
	ASTERNAV_SIM=$(SIM) nice -n 10 $(BIN)/asternav eval soak --minutes $(SOAK_MINUTES) \
		--json $(OUT)/soak/soak.json --report $(OUT)/soak/soak.md

model: install ## train, export and evaluate the lite model from scratch (about 70 min on 2 cores)
	@test -f $(OUT)/banks/coded/bank.json || $(BIN)/asternav bank simulate --aperture coded --out $(OUT)/banks/coded
	@if test -f $(MODEL_RUN)/ckpt.pt; then $(BIN)/asternav train --resume $(MODEL_RUN); \
	else $(BIN)/asternav train --config configs/asternet-lite.toml --out $(MODEL_RUN) \
		--set data.bank=$(OUT)/banks/coded; fi
	$(BIN)/asternav export --checkpoint $(MODEL_RUN)/best.pt --out $(MODEL)
	cp $(MODEL_RUN)/config.toml $(basename $(MODEL)).config.toml
	$(BIN)/asternav eval --model $(MODEL) --bank $(OUT)/banks/coded --count 512 \
		--json $(basename $(MODEL)).eval.json --report $(basename $(MODEL)).report
	$(BIN)/asternav eval breakdown --model $(MODEL) --bank $(OUT)/banks/coded \
		--report $(basename $(MODEL)).report --quiet

figures: install ## the paper's benchtop Figs. 6, 7, 8 and 10 (asternav eval bench, about 5 min); out/figures
	$(BIN)/asternav eval bench --json $(OUT)/figures/figures.json --report $(OUT)/figures

aperture-study: install ## the aperture comparison: one recipe trained on each aperture, 3 seeds (~1 h on 2 cores); out/aperture-study
	$(BIN)/asternav study apertures --config configs/aperture-study.toml --seeds 3 \
		--out $(OUT)/aperture-study

FIG8 := $(OUT)/fig8
FIG8_EVAL := --bank $(OUT)/banks/coded --count 128 --synth-config configs/synth-physical.toml --quiet

fig8: install ## the paper's Fig. 8: AsterNet-lite, template matching and the DoG paths on the same frames
	@test -f $(OUT)/banks/coded/bank.json || $(BIN)/asternav bank simulate --aperture coded --out $(OUT)/banks/coded
	$(BIN)/asternav eval --model $(MODEL) $(FIG8_EVAL) --json $(FIG8)/asternet-lite.json
	$(BIN)/asternav eval --classic tm --frames-like $(MODEL) $(FIG8_EVAL) --json $(FIG8)/tm.json
	$(BIN)/asternav eval --classic multiscale --frames-like $(MODEL) $(FIG8_EVAL) --json $(FIG8)/multiscale.json
	$(BIN)/asternav eval --classic dog --frames-like $(MODEL) $(FIG8_EVAL) --json $(FIG8)/dog.json
	$(BIN)/asternav compare $(FIG8)/asternet-lite.json $(FIG8)/tm.json $(FIG8)/multiscale.json \
		$(FIG8)/dog.json \
		--markdown $(FIG8)/fig8.md --plot $(FIG8)/fig8.png

# cargo-fuzz targets (fuzz/fuzz_targets/), each run for FUZZ_SECONDS in turn. New inputs
# go to out/fuzz/corpus; crashes to fuzz/artifacts (docs/hardening.md).
FUZZ_SECONDS ?= 600
FUZZ_TARGETS := onboard_config bank_manifest frame_decoders mavlink_stream telemetry_decoder

fuzz: ## run every fuzz target for FUZZ_SECONDS (default 600) s; needs nightly Rust and cargo-fuzz
	@for target in $(FUZZ_TARGETS); do \
		mkdir -p $(OUT)/fuzz/corpus/$$target; \
		cargo +nightly fuzz run --debug-assertions --target-dir $(TARGET_DIR)/fuzz $$target \
			$(OUT)/fuzz/corpus/$$target fuzz/corpus/$$target -- \
			-max_total_time=$(FUZZ_SECONDS) -rss_limit_mb=2048 -print_final_stats=1 || exit 1; \
	done

test: install lint test-rust test-python ## install, then run every check and test

lint: ## formatting and lints, Rust and Python
	cargo fmt --all -- --check
	cargo fmt --manifest-path fuzz/Cargo.toml -- --check
	cargo clippy --workspace --all-targets --locked --features asternav-core/onboard,asternav-core/v4l2,asternav-core/tls -- -D warnings
	$(BIN)/ruff check py
	$(BIN)/ruff format --check py
	$(BIN)/mypy

test-rust: ## Rust unit and integration tests of the core, onboard runtime included
	ORT_DYLIB_PATH=$(ORT_LIB) cargo test -p asternav-core --features $(ONBOARD_FEATURES) --locked

test-python: onboard ## pytest through the bindings, and the onboard binary against real peers
	ASTERNAV_ONBOARD=$(ONBOARD) ASTERNAV_SIM=$(SIM) $(BIN)/python -m pytest

