"""The house rule the code is laid out by: one stack of layers over the three packages — the shared base, the
stages in their order, VSCDNet (which builds on the stages below it and serves the labelling above it), the
labelling, the pipelines that wire them, and the commands on top. A module imports only its own layer and those
below, never a later one, so every dependency runs one way (``from X import Y`` counts as importing ``X.Y``
where that is a module; lazy imports inside functions count too)."""

import ast
from pathlib import Path

ROOT = Path(__file__).parents[1]
PACKAGES = ("annotator", "vscd_model", "pipelines")
LAYERS = {"annotator.errors": 0, "annotator.boxes": 0, "annotator.geometry": 0, "annotator.metrics": 0,
          "annotator.io": 0, "annotator.signals": 0, "annotator.threads": 0, "annotator.training": 0,
          "annotator.score": 1,
          "annotator.synth": 2, "annotator.ingest": 3, "annotator.matching": 4, "annotator.reconstruction": 5,
          "annotator.warps": 6, "annotator.segment": 7, "vscd_model": 8, "annotator.label": 9,
          "annotator.matching.chain": 10,  # the matching stages chained for a job: used by the pipelines and above
          "pipelines": 10, "annotator.eval": 11, "annotator.bench": 11, "annotator.batch": 11, "annotator.cli": 12}


def _layer(module: str) -> int:
    """The layer of ``module``: that of its longest listed prefix."""
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in LAYERS:
            return LAYERS[".".join(parts[:n])]
    raise KeyError(module)


def _is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def imported(source: str, own: str, is_package: bool = False) -> set[str]:
    """The project modules ``source`` (the text of module ``own``) imports."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's own package
                package = own.split(".")[:len(own.split(".")) - node.level + is_package]
                base = ".".join(package + ([base] if base else []))
            for alias in node.names:
                full = f"{base}.{alias.name}"
                names.add(full if _is_module(full) else base)
    return {n for n in names if n.split(".")[0] in PACKAGES}


def _modules():
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            yield ".".join(p for p in rel.parts if p != "__init__"), path


def test_every_top_level_module_has_a_layer():
    top = {f"annotator.{p.stem if p.is_file() else p.name}" for p in (ROOT / "annotator").iterdir()
           if p.name != "__init__.py" and (p.suffix == ".py" or (p / "__init__.py").is_file())}
    assert top == {name for name in LAYERS if name.startswith("annotator.") and name.count(".") == 1}


def test_the_rule_reads_from_imports_and_relative_imports():
    """What the rule would miss if it read only ``node.module``: the submodule named after ``import``."""
    assert imported("from annotator.matching import chain", "annotator.warps.auto") == {"annotator.matching.chain"}
    assert imported("from annotator.matching.chain import describe", "x") == {"annotator.matching.chain"}
    assert imported("from . import chain", "annotator.matching.features") == {"annotator.matching.chain"}
    assert imported("from .modeling import vscdnet", "vscd_model.build") == {"vscd_model.modeling.vscdnet"}
    assert imported("from . import build", "vscd_model", is_package=True) == {"vscd_model.build"}
    assert imported("def f():\n    from pipelines.pair import pipeline", "annotator.eval.labels") == \
        {"pipelines.pair.pipeline"}
    assert _layer("annotator.matching.chain") > _layer("annotator.warps.auto")


def test_no_module_imports_a_later_layer():
    wrong = []
    for own, path in _modules():
        for name in imported(path.read_text(), own, path.name == "__init__.py"):
            if _layer(name) > _layer(own):
                wrong.append(f"{own} imports {name}")
    assert not wrong, wrong
