"""Held-out generated data, by one rule: a generated pair is identified by (generator seed, pair
index). Pair i of ``annotate synth --seed S`` is (S, i); the segmenter's training renders of
``seed`` S take pair 0 of seeds S, S+1, ... A split is a set of such pairs, and an evaluation is
refused when its pairs meet any split a model was trained or validated on."""

from __future__ import annotations

from dataclasses import dataclass

from annotator.errors import InputError


@dataclass(frozen=True)
class PairSet:
    name: str
    seed: int
    pairs: int
    one_per_seed: bool = False  # pair k is (seed + k, 0), not (seed, k)

    def ids(self) -> set[tuple[int, int]]:
        return {(self.seed + k, 0) if self.one_per_seed else (self.seed, k) for k in range(self.pairs)}

    def describe(self) -> str:
        last = self.seed + self.pairs - 1
        return f"{self.name} (seeds {self.seed}..{last})" if self.one_per_seed else f"{self.name} (seed {self.seed})"

    def as_split(self) -> str:
        return self.describe().replace(" (", " split (", 1)


def model_splits(card: dict) -> list[PairSet]:
    """The splits a model.json records: VSCDNet's ``splits``, the segmenter's seed ranges."""
    found = [PairSet(name, s["seed"], s["pairs"]) for name, s in card.get("splits", {}).items()]
    for key in ("train_seeds", "train_seeds_hard", "val_seeds"):
        if key in card:
            lo, hi = card[key]
            found.append(PairSet(key.replace("_", " "), lo, hi - lo, one_per_seed=True))
    return found


def check_held_out(evaluated: PairSet, card: dict) -> None:
    """Refuse an evaluation whose pairs meet a split of the model described by ``card``."""
    for split in model_splits(card):
        if evaluated.ids() & split.ids():
            raise InputError(f"{evaluated.describe()} overlap the model's {split.as_split()}; "
                             "evaluate on another seed")
