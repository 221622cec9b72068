# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# Both create .venv/ (the pinned CPU torch wheel first, so pip never pulls a CUDA build).
VENV := .venv
BIN := $(VENV)/bin
TORCH := torch==2.13.0

.PHONY: demo test bench example clean

$(BIN)/annotate: pyproject.toml
	python3 -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet $(TORCH)
	$(BIN)/pip install --quiet -e '.[test]'
	touch $@

demo: $(BIN)/annotate
	$(BIN)/annotate ingest examples/pair_0000/reference.mp4 --out demo_out --keyframes 32
	$(BIN)/annotate match --query examples/pair_0000/query.mp4 --target examples/pair_0000/auxiliary.mp4 \
		--out demo_out/match --reconstruct --intrinsics 277.128,277.128,159.5,119.5 > demo_out/match.txt
	grep -v '^{' demo_out/match.txt
	$(BIN)/annotate -q predict --ref examples/pair_0000/reference.mp4 --query examples/pair_0000/query.mp4 \
		--out demo_out/predict --keyframes 32 | grep -v '^{'
	$(BIN)/annotate -q score --labels examples/pair_0000 --pred demo_out/predict | grep -v '^{'

test: $(BIN)/annotate
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

bench: $(BIN)/annotate
	taskset -c 0 $(BIN)/annotate bench synth --pairs 3
	$(BIN)/annotate -q bench model --keyframes 32

# Regenerates the committed example (deterministic for the seed).
example: $(BIN)/annotate
	rm -rf examples/pair_0000
	$(BIN)/annotate -q synth --out examples --pairs 1 --seed 7 --frames 60-70

clean:
	rm -rf demo_out
