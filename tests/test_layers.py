"""The house rule the code is laid out by: a stage imports only the stages before it (and the
shared base), never a later one; evaluation, benchmarks and the CLI sit on top."""

import ast
from pathlib import Path

ROOT = Path(__file__).parents[1] / "annotator"
LAYERS = {"errors": 0, "geometry": 0, "metrics": 0, "io": 0, "signals": 0, "threads": 0, "training": 0, "synth": 1,
          "ingest": 2, "matching": 3, "warps": 4, "segment": 5, "label": 6, "score": 6, "eval": 7, "bench": 7,
          "batch": 7, "cli": 8}
COMPOSITIONS = {"annotator.matching.chain": 6}  # the matching stages chained for a job: used from above only


def _layer(module: str) -> int:
    if module in COMPOSITIONS:
        return COMPOSITIONS[module]
    parts = module.split(".")
    return LAYERS[parts[1]] if len(parts) > 1 else 0


def test_every_module_has_a_layer():
    top = {p.stem if p.is_file() else p.name for p in ROOT.iterdir() if p.name != "__init__.py"
           and (p.suffix == ".py" or (p / "__init__.py").is_file())}
    assert top == set(LAYERS)


def test_no_stage_imports_a_later_stage():
    wrong = []
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT.parent).with_suffix("")
        own = ".".join(p for p in rel.parts if p != "__init__")
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.module else
                     [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            for name in names:
                if name.startswith("annotator.") and _layer(name) > _layer(own):
                    wrong.append(f"{own} imports {name}")
    assert not wrong, wrong
