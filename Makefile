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
	$(BIN)/pip install --quiet -e '.[test,batch]'
	touch $@

EX := examples/pair_0000
demo: $(BIN)/annotate
	$(BIN)/annotate pair --query $(EX)/query.mp4 --aux $(EX)/auxiliary.mp4 --ref $(EX)/reference.mp4 \
		--prompts $(EX)/prompts.json --no-proposals --intrinsics 277.128,277.128,159.5,119.5 --out demo_out/pair \
		| grep -v '^{'
	@echo "== the bundled VSCDNet scored against the labels just made"
	$(BIN)/annotate -q score --labels demo_out/pair/labels --model bundled --ref $(EX)/reference.mp4 \
		--query $(EX)/query.mp4 --out demo_out/predict | grep -v '^{'
	@echo "== the labels scored against the example's exact ground truth"
	$(BIN)/annotate -q score --labels $(EX) --pred demo_out/pair/labels | grep -v '^{'
	@echo "review: .venv/bin/annotate review demo_out/pair   (the Rerun viewer)"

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
	$(BIN)/python -c "from annotator.eval.labels import write_oracle_prompts; write_oracle_prompts('$(EX)')"

clean:
	rm -rf demo_out
