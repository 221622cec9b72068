"""Options shared by the commands, each validated by argparse before any work starts: a bad
value ends with argparse's one-line usage error (exit 2) naming the option and the accepted range.

Also the output check every writing command runs first (:func:`check_output`)."""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import os
import re
import tempfile
from collections.abc import Sequence
from pathlib import Path

from annotator.errors import InputError
from annotator.io import USER_CACHE
from annotator.io.atomic import check_replaceable

MAX_SIDE = 8192  # the largest frame side any command accepts


def integer(lo: int, hi: int | None = None):
    """An int in [lo, hi]."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"expected {lo} <= N" + (f" <= {hi}" if hi is not None else "")
                                             + f", got {value}")
        return value
    return parse


def number(lo: float, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False):
    """A finite float in [lo, hi] (open ends where asked)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        ok = math.isfinite(value) and (value > lo if lo_open else value >= lo)
        ok = ok and (hi is None or (value < hi if hi_open else value <= hi))
        if not ok:
            rng = f"{lo} {'<' if lo_open else '<='} X" + (f" {'<' if hi_open else '<='} {hi}" if hi is not None else "")
            raise argparse.ArgumentTypeError(f"expected a finite number with {rng}, got {text!r}")
        return value
    return parse


def int_range(lo: int, hi: int):
    """'LO-HI' or 'N' with lo <= LO <= HI <= hi → [LO, HI]."""
    def parse(text: str) -> list[int]:
        try:
            a, _, b = text.partition("-")
            a, b = int(a), int(b or a)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected N or LO-HI, got {text!r}") from None
        if not lo <= a <= b <= hi:
            raise argparse.ArgumentTypeError(f"expected {lo} <= LO <= HI <= {hi}, got {text!r}")
        return [a, b]
    return parse


def size(text: str) -> list[int]:
    """'WxH', each side 16..MAX_SIDE."""
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}") from None
    if not (16 <= w <= MAX_SIDE and 16 <= h <= MAX_SIDE):
        raise argparse.ArgumentTypeError(f"expected sides between 16 and {MAX_SIDE}, got {text!r}")
    return [w, h]


def intrinsics(text: str) -> list[float]:
    """'FX,FY,CX,CY': focal lengths > 0, principal point >= 0, all finite."""
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY numbers, got {text!r}") from None
    if len(values) != 4 or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected four finite numbers FX,FY,CX,CY, got {text!r}")
    if values[0] <= 0 or values[1] <= 0 or values[2] < 0 or values[3] < 0:
        raise argparse.ArgumentTypeError(f"expected FX, FY > 0 and CX, CY >= 0, got {text!r}")
    return values


def int_list(lo: int, hi: int):
    """'A,B,C' with every value in [lo, hi]."""
    one = integer(lo, hi)

    def parse(text: str) -> list[int]:
        return [one(x) for x in text.split(",")]
    return parse


def folder_name(text: str) -> str:
    """One plain folder name: letters, digits, '.', '_', '-'; not '.' or '..'."""
    if not re.fullmatch(r"[A-Za-z0-9._-]+", text) or set(text) == {"."}:
        raise argparse.ArgumentTypeError(f"expected one plain folder name (letters, digits, . _ -), got {text!r}")
    return text


def max_side(text: str) -> int:
    value = integer(0, MAX_SIDE)(text)
    if 0 < value < 16:
        raise argparse.ArgumentTypeError(f"expected 0 (as is) or 16..{MAX_SIDE}, got {value}")
    return value


def resolution(text: str) -> int:
    value = integer(0, MAX_SIDE)(text)
    if 0 < value < 256:
        raise argparse.ArgumentTypeError(f"expected 0 (native) or 256..{MAX_SIDE} (lower resolutions distort "
                                         f"the F1), got {value}")
    return value


class ConfNames(Sequence):
    """The names of a module's ``confs`` (or another collection of names) as an option's choices, read when
    argparse first needs them (a value given, that command's help): building the parser imports no stage module,
    so ``annotate --help`` and a usage error never wait for torch or OpenCV."""

    def __init__(self, module: str, attribute: str = "confs"):
        self.module, self.attribute = module, attribute
        self._names: list[str] | None = None

    def _load(self) -> list[str]:
        if self._names is None:
            names = getattr(importlib.import_module(self.module), self.attribute)
            self._names = sorted(names) if isinstance(names, dict) else list(names)
        return self._names

    def __getitem__(self, i):
        return self._load()[i]

    def __len__(self) -> int:
        return len(self._load())


def add_named(p: argparse.ArgumentParser, flag: str, names: ConfNames, default: str, metavar: str,
              help: str) -> None:
    """An option taking one of ``names``; the help lists them (``%(choices)s`` is expanded only when shown)."""
    p.add_argument(flag, choices=names, default=default, metavar=metavar,
                   help=f"{help}: %(choices)s (default {default})")


def add_warp(p: argparse.ArgumentParser, default: str = "auto") -> None:
    add_named(p, "--warp", ConfNames("annotator.warps", "WARPS"), default, "MODE",
              "how disappeared objects reach the query")

SEED = integer(0, 2**32 - 1)
VSCD_MODEL_HELP = ("'bundled' (generated pairs only), 'bundled-real' (continued on real images) or a folder written "
                   "by 'annotate train model'")
COUNT = integer(1, 100_000)
PROBABILITY = number(0.0, 1.0)
SHARE = number(0.0, 1.0, hi_open=True)


def add_proposals_model(p: argparse.ArgumentParser) -> None:
    p.add_argument("--proposals-model", default="bundled", metavar="MODEL",
                   help=f"the VSCDNet the automatic proposals run: {VSCD_MODEL_HELP} (default bundled; "
                        "bundled-real finds more on real rooms and is for non-commercial research use: README)")


SEGMENT_EVERY = 2  # propagation's default (annotator.label.propagate.confs; a test holds the two together)


def add_segment_every(p: argparse.ArgumentParser) -> None:
    p.add_argument("--segment-every", type=COUNT, metavar="N",
                   help=f"run the segmenter on every N-th frame of a track; on the frames between, carry its mask "
                        f"by the features' motion where they move together (default {SEGMENT_EVERY}; 1: segment "
                        "every frame, slower)")


def add_seed(p: argparse.ArgumentParser, default: int = 0, help: str = "random seed") -> None:
    p.add_argument("--seed", type=SEED, default=default, help=f"{help} (0..2^32-1; default {default})")


def add_preset(p: argparse.ArgumentParser, help: str = "generator preset") -> None:
    add_named(p, "--preset", ConfNames("annotator.synth.generate"), "default", "PRESET", help)


def add_pairs(p: argparse.ArgumentParser, default: int, help: str = "number of generated pairs") -> None:
    p.add_argument("--pairs", type=COUNT, default=default, help=f"{help} (default {default})")


def add_held_out_pairs(p: argparse.ArgumentParser, pairs: int) -> None:
    """--pairs, --seed and --preset of the generated pairs an evaluation runs on."""
    add_pairs(p, pairs)
    add_seed(p, help="generator seed of the evaluated pairs (never a training or validation seed)")
    add_preset(p)


@contextlib.contextmanager
def work_folder(work: Path | None, inputs: list[Path | None] = ()):
    """``--work`` when given (checked like an output folder; reruns reuse what is there), else a
    temporary folder removed afterwards."""
    if work is not None:
        check_output(work, list(inputs))
        yield Path(work)
        return
    with tempfile.TemporaryDirectory() as tmp:
        yield Path(tmp)


def held_out_pairs(args, work: Path) -> list[Path]:
    """The pairs an evaluation runs on: those of --data, or --pairs generated with --seed / --preset under ``work``."""
    from annotator.io.pairs import find_pairs
    from annotator.synth import generate

    if getattr(args, "data", None):
        return find_pairs(args.data)
    conf = generate.make_conf(args.preset, changes=getattr(args, "changes", None))
    return generate.main(conf, work / "pairs", pairs=args.pairs, seed=args.seed, progress=not args.quiet)


def add_keyframes(p: argparse.ArgumentParser, help: str = "keyframes per video, linspace(0, L-1, T).round()") -> None:
    p.add_argument("--keyframes", type=COUNT, default=32, help=f"{help}; at most every frame once (default 32)")


def add_precision(p: argparse.ArgumentParser) -> None:
    p.add_argument("--precision", choices=["auto", "float32", "bfloat16"], default="auto",
                   help="VSCDNet's arithmetic: auto = bfloat16 where the CPU has it in hardware (AVX512-BF16/AMX; "
                        "2x faster, F1 within a thousandth), else float32")


def add_json(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print only the JSON line")


def add_cache(p: argparse.ArgumentParser, name: str, what: str) -> None:
    p.add_argument("--cache", type=Path, default=USER_CACHE / name, help=f"{what} (default {USER_CACHE / name})")


def add_recordings(p: argparse.ArgumentParser) -> None:
    p.add_argument("--recordings", type=Path, action="append", default=[], metavar="DIR",
                   help="read the recordings a labels.json names under DIR too (repeatable; by default only those "
                        "in the folder that holds the labels folder: a labels folder from elsewhere could name any "
                        "file)")


def add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="replace the output even when it holds files this command did not write")


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def check_output(out: Path, inputs: list[Path | None] = (), kind: str | None = None, force: bool = False) -> None:
    """Before any work: the inputs exist; ``out`` is a folder path that can be written, holds none of the inputs and
    lies inside none of them; with ``kind`` (outputs replaced whole) it is absent, empty or an
    earlier output of that kind (else ``--force``)."""
    for inp in inputs:  # a missing input is the first thing to say
        if inp is not None and not Path(inp).exists():
            raise InputError(f"{inp}: no such file or folder")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: is a file, not a folder; give a folder path for --out")
    resolved = out.resolve()
    for inp in inputs:
        if inp is None:
            continue
        src = Path(inp).resolve()
        if _inside(src, resolved):
            raise InputError(f"{out}: contains the input {inp}; write the output to another folder")
        if src.is_dir() and _inside(resolved, src):
            raise InputError(f"{out}: lies inside the input folder {inp}; write the output elsewhere")
    existing = next(p for p in (resolved, *resolved.parents) if p.exists())
    if not existing.is_dir():
        raise InputError(f"{out}: {existing} is a file, not a folder; give a folder path for --out")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"{existing}: permission denied (not writable); choose a writable output folder")
    if kind is not None:
        check_replaceable(out, kind, force)
