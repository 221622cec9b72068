"""Compose the matching stages for one triple of recordings (query, auxiliary, reference).

    ingest → features (one cache) → vocabulary + global descriptors → frame matches per target

Everything is cached under ``out``: a rerun with the same inputs decodes, extracts and matches
nothing (verified matches of a pair are recomputed only when a warp asks for them)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import json

from annotator import ingest
from annotator.errors import InputError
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
    fs = {name: ingest.main(conf["ingest"], path, out, name=name, progress=progress) for name,
          path in recordings.items()}
    sizes = {fs[n].size for n in fs}
    if len(sizes) > 1:
        raise InputError(f"recordings have different working sizes {sorted(sizes)}; record them with one camera "
                         "setting or resize them to one size")
    feats = {name: features.main(conf["features"], f, out, progress=progress) for name, f in fs.items()}
    feature_keys = {name: json.loads((f.root / "index.json").read_text()) for name, f in feats.items()}
    matches, verifiers, g = {}, {}, None
    for target in targets:
        path = out / "matches" / f"query_to_{target}.json"
        key = {"conf": conf["frames"], "features": [feature_keys["query"], feature_keys[target]]}
        ms = frames.load(path, key)
        if ms is None:
            if g is None:  # one vocabulary over every recording of the job
                vocab = retrieval.Vocabulary.learn(conf["frames"]["retrieval"], list(feats.values()))
                g = {name: retrieval.global_descriptors(vocab, f) for name, f in feats.items()}
            ms, ver = frames.match_frames(conf["frames"], feats["query"], feats[target], g["query"], g[target],
                                          fs["query"].size)
            frames.save(ms, path, key)
        else:
            ver = frames.PairVerifier(conf["frames"]["match"], feats["query"], feats[target], fs["query"].size)
        matches[target], verifiers[target] = ms, ver
    return MatchedRecordings(fs, feats, matches, verifiers)



def match_rows(m: MatchedRecordings, target: str) -> list[dict]:
    """One row per query frame, in source frame numbers: its match in ``target`` and the verdict."""
    fq, ft = m.frames["query"], m.frames[target]
    return [{"query_frame": fq.source_indices[fm.query], "target_frame": ft.source_indices[fm.target],
             "inliers": fm.inliers, "confidence": fm.confidence, "flagged": fm.flagged, "reason": fm.reason,
             "neighbourhood": [ft.source_indices[j] for j in fm.neighbourhood]} for fm in m.matches[target]]


def table(rows: list[dict]) -> str:
    return "\n".join(f"query {r['query_frame']:5d} -> target {r['target_frame']:5d}  inliers {r['inliers']:4d}  "
                     f"confidence {r['confidence']:.2f}" + (f"  FLAGGED: {r['reason']}" if r["flagged"] else "")
                     for r in rows)
