"""The matching stages chained for one job's recordings (query and its targets):

    ingest → features (per recording) → retrieval (one vocabulary) → matches (per target)

Each stage writes a keyed artefact under ``out`` that the next one reads: a rerun with the same
inputs decodes, extracts, learns and matches nothing, and a changed input recomputes exactly the
stages after it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from annotator import ingest
from annotator.errors import InputError
from annotator.ingest import FrameSet
from annotator.matching import features, matches, retrieval
from annotator.matching.features import FeatureSet
from annotator.matching.matches import FrameMatch, PairVerifier
from annotator.matching.retrieval import RetrievalIndex

confs = {"default": {"ingest": {"stride": 1, "max_side": 640}, "features": features.confs["rootsift"],
                     "matches": matches.confs["default"]}}


@dataclass
class MatchedRecordings:
    frames: dict[str, FrameSet]
    features: dict[str, FeatureSet]
    retrieval: RetrievalIndex
    matches: dict[str, list[FrameMatch]]  # target recording -> one FrameMatch per query frame
    verifiers: dict[str, PairVerifier]  # the verified matches of every tried pair


def _ingest_conf(conf: dict, sampling: dict | None) -> dict:
    """The conf's ingest settings, with ``sampling`` (e.g. {"stride": 5} or {"keyframes": 32}) replacing its
    frame sampling."""
    if not sampling:
        return conf["ingest"]
    return {**{k: v for k, v in conf["ingest"].items() if k not in ("stride", "every_s", "keyframes")}, **sampling}


def describe(conf: dict, name: str, path: Path, out: Path, sampling: dict | None = None,
             progress: bool = True) -> tuple[FrameSet, FeatureSet]:
    """One more recording's working frames and features, cached under ``out`` as :func:`main` caches its own
    (e.g. the reference's keyframes for the view-coverage stage, where the job matches no reference)."""
    frames = ingest.main(_ingest_conf(conf, sampling), path, out, name=name, progress=progress)
    return frames, features.main(conf["features"], frames, out, progress=progress)


def main(conf: dict, recordings: dict[str, Path], out: Path, targets=("auxiliary", "reference"),
         progress: bool = True, query_sampling: dict | None = None) -> MatchedRecordings:
    """``recordings`` maps "query" and each target name to a video or folder; ``query_sampling``
    (e.g. {"stride": 5} or {"keyframes": 32}) samples the query only, the targets keep every frame."""
    frame_sets = {name: ingest.main(_ingest_conf(conf, query_sampling if name == "query" else None), path, out,
                                    name=name, progress=progress)
                  for name, path in recordings.items()}
    sizes = {f.size for f in frame_sets.values()}
    if len(sizes) > 1:
        raise InputError(f"recordings have different working sizes {sorted(sizes)}; record them with one camera "
                         "setting or resize them to one size")
    feats = {name: features.main(conf["features"], f, out, progress=progress) for name, f in frame_sets.items()}
    index = retrieval.main(conf["matches"]["retrieval"], feats, out)
    found = {target: matches.main(conf["matches"], feats["query"], feats[target], index, target,
                                  frame_sets["query"].size, out) for target in targets}
    return MatchedRecordings(frame_sets, feats, index, {t: found[t][0] for t in targets},
                             {t: found[t][1] for t in targets})


def match_rows(m: MatchedRecordings, target: str) -> list[dict]:
    """One row per query frame, in source frame numbers: its match in ``target`` and the verdict."""
    query_frames, target_frames = m.frames["query"], m.frames[target]
    return [{"query_frame": query_frames.source_indices[fm.query],
             "target_frame": target_frames.source_indices[fm.target],
             "inliers": fm.inliers, "confidence": fm.confidence, "flagged": fm.flagged, "reason": fm.reason,
             "neighbourhood": [target_frames.source_indices[j] for j in fm.neighbourhood]} for fm in m.matches[target]]


def table(rows: list[dict]) -> str:
    return "\n".join(f"query {r['query_frame']:5d} -> target {r['target_frame']:5d}  inliers {r['inliers']:4d}  "
                     f"confidence {r['confidence']:.2f}" + (f"  FLAGGED: {r['reason']}" if r["flagged"] else "")
                     for r in rows)
