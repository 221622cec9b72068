"""Compose the matching stages for one triple of recordings (query, auxiliary, reference).

    ingest → features (one cache) → vocabulary + global descriptors → frame matches per target

Everything is cached under ``out``; a rerun with the same inputs recomputes nothing but the
vocabulary-based descriptors (seconds)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from annotator import ingest
from annotator.ingest import FrameSet
from annotator.matching import features, frames, retrieval
from annotator.matching.features import FeatureSet
from annotator.matching.frames import FrameMatch, PairVerifier

confs = {"default": {"ingest": {"stride": 1, "max_side": 640}, "features": features.confs["rootsift"],
                     "frames": frames.confs["default"]}}


@dataclass
class MatchedRecordings:
    frames: dict[str, FrameSet]
    features: dict[str, FeatureSet]
    matches: dict[str, list[FrameMatch]]  # target recording -> one FrameMatch per query frame
    verifiers: dict[str, PairVerifier]  # keeps the verified matches of every tried pair


def main(conf: dict, recordings: dict[str, Path], out: Path, targets=("auxiliary", "reference"),
         progress: bool = True) -> MatchedRecordings:
    """``recordings`` maps "query" and each target name to a video or folder."""
    fs = {name: ingest.main(conf["ingest"], path, out, name=name, progress=progress) for name, path in recordings.items()}
    sizes = {fs[n].size for n in fs}
    if len(sizes) > 1:
        from annotator.errors import InputError

        raise InputError(f"recordings have different working sizes {sorted(sizes)}; record them with one camera "
                         "setting or resize them to one size")
    feats = {name: features.main(conf["features"], f, out, progress=progress) for name, f in fs.items()}
    vocab = retrieval.Vocabulary.learn(conf["frames"]["retrieval"], list(feats.values()))
    g = {name: retrieval.global_descriptors(vocab, f) for name, f in feats.items()}
    matches, verifiers = {}, {}
    for target in targets:
        ms, ver = frames.match_frames(conf["frames"], feats["query"], feats[target], g["query"], g[target],
                                      fs["query"].size)
        frames.save(ms, out / "matches" / f"query_to_{target}.json", {"conf": conf["frames"]})
        matches[target], verifiers[target] = ms, ver
    return MatchedRecordings(fs, feats, matches, verifiers)

