"""``annotate pair``: the labelling job for one triple of recordings, wired from the stages by
conf name (hloc's shape: each stage reads the files the previous one wrote, under ``out/work``).

    ingest → features → retrieval → matches (query → auxiliary; query → reference where an object is prompted there)
           → colmap (unless --warp homography) → coverage (with proposals: the reference's views in it)
           → tracks (proposals + prompts, propagated by the segmenter;
           or any mask source) → union (labels/, labels/coco.json) → review.rrd
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from annotator.errors import InputError
from annotator.geometry import PinholeCamera
from annotator.io.atomic import claim_entries, write_json
from annotator.io.pairs import read_meta
from annotator.io.recording import fingerprint, open_recording
from annotator.label import prompts as prompts_file
from annotator.label import proposals, propagate, review, union
from annotator.label.tracks import MaskSource
from annotator.threads import blas_on_one_thread
from annotator.matching import chain
from annotator.reconstruction import coverage, reconstruct

SUMMARY = "summary.json"
OUTPUTS = ("labels", "review.rrd", SUMMARY, "work")  # what a run writes into its --out folder
confs = {"default": {"chain": "default", "reconstruct": "default", "coverage": "default", "propagate": "default",
                     "proposals": "vscdnet", "union": "default"}}


@dataclass
class Inputs:
    query: Path
    auxiliary: Path
    reference: Path | None = None
    prompts: Path | None = None
    segmenter: str = "bundled"
    intrinsics: list[float] | None = None  # fx, fy, cx, cy at the source resolution
    query_sampling: dict | None = None  # {"stride": N} or {"keyframes": T}: the query frames labelled
    proposals: bool = True  # propose the changed objects (besides the prompted ones)
    source: MaskSource | None = None  # instead of prompts and proposals (e.g. the exact ground truth)

    @cached_property
    def fingerprints(self) -> dict[str, str | None]:
        """Each recording's content fingerprint (``recording.fingerprint``), read once for the key, the checks and
        labels.json."""
        return {name: None if getattr(self, name) is None else fingerprint(getattr(self, name))
                for name in ("query", "auxiliary", "reference")}

    def key(self, conf: dict) -> str:
        """Identifies what a run of these inputs with the pipeline ``conf`` produces: the recordings' content, the
        prompts, the options and every stage's settings."""
        parts = {"segmenter": self.segmenter, "intrinsics": self.intrinsics, "conf": resolved(conf),
                 "query_sampling": self.query_sampling, "proposals": self.proposals,
                 "prompts": hashlib.sha1(Path(self.prompts).read_bytes()).hexdigest() if self.prompts else None}
        for name in ("query", "auxiliary", "reference"):
            path = getattr(self, name)
            parts[name] = None if path is None else [str(Path(path).resolve()), self.fingerprints[name]]
        return hashlib.sha1(json.dumps(parts, sort_keys=True).encode()).hexdigest()

    @classmethod
    def for_generated_pair(cls, pair: Path, **kwargs) -> "Inputs":
        """A generated pair's three recordings and its exact camera (the intrinsics a user would give)."""
        meta = read_meta(pair)
        recs = {r: Path(pair) / meta["recordings"][r]["path"] for r in ("query", "auxiliary", "reference")}
        camera = meta["camera"]
        return cls(recs["query"], recs["auxiliary"], recs["reference"],
                   intrinsics=[camera[k] for k in ("fx", "fy", "cx", "cy")], **kwargs)


STAGES = {"chain": chain.confs, "reconstruct": reconstruct.confs, "coverage": coverage.confs,
          "propagate": propagate.confs, "proposals": proposals.confs, "union": union.confs}


def make_conf(name: str = "default", warp: str = "auto", restrict_masks: bool = True,
              refine_masks: bool = True, proposals_model: str = "bundled", segment_every: int | None = None) -> dict:
    """The pipeline conf ``name`` with the command's options set in the stage each belongs to: ``warp`` in the
    union's (where it is not ``homography`` a reconstruction is made), the masks' restriction to what a prompt
    allows (``segment.prompt_region``), their refinement on the image's edges (``segment.refine``) and the frames
    the segmenter runs on (``segment_every``; None: the conf's) in propagation's, the VSCDNet the automatic
    proposals run (a shipped model's name or a folder) in theirs."""
    conf = resolved(confs[name])
    propagation = dict(conf["propagate"], restrict_masks=restrict_masks, refine_masks=refine_masks)
    if segment_every is not None:
        propagation["segment_every"] = segment_every
    return dict(conf, propagate=propagation, union=dict(conf["union"], warp=warp),
                proposals=dict(conf["proposals"], model=str(proposals_model)))


def resolved(conf: dict) -> dict:
    """``conf`` with every stage's conf given by name looked up in that stage's ``confs`` (a dict stays)."""
    return {stage: STAGES[stage][value] if isinstance(value, str) else value for stage, value in conf.items()}


@dataclass
class Job:
    """One run of the pipeline, as a batch holds it: its inputs and its conf (``make_conf``)."""

    inputs: Inputs
    conf: dict

    def key(self) -> str:
        return self.inputs.key(self.conf)


def check_auxiliary(inputs: Inputs) -> None:
    """Refuse an auxiliary recording that is the query itself (by content): a disappeared object has no pixels in the
    query, so it would be segmented there as nothing, or come out as appeared."""
    if inputs.fingerprints["auxiliary"] == inputs.fingerprints["query"]:
        raise InputError(f"{inputs.auxiliary}: the auxiliary recording is the query itself; it must show every object "
                         "of both visits (the disappeared ones too) on a path like the query's: give that recording "
                         "as --aux (or the reference, where no auxiliary video was recorded)")


@dataclass
class Result:
    summary: dict  # what the command prints (JSON-ready)
    tracks: list  # the object tracks, for evaluation


@blas_on_one_thread()
def main(conf: dict, inputs: Inputs, out: Path, progress: bool = True, force: bool = False,
         verbose: bool = False) -> Result:
    out, work = Path(out), Path(out) / "work"
    inputs_key = inputs.key(conf) if inputs.source is None else None
    conf = resolved(conf)
    recordings = {"query": inputs.query, "auxiliary": inputs.auxiliary}
    if inputs.reference is not None:
        recordings["reference"] = inputs.reference
    given = {name: (rec.num_frames, rec.size) for name, rec in
             ((name, open_recording(path)) for name, path in recordings.items())}
    prompts = prompts_file.load(inputs.prompts, given) if inputs.prompts else prompts_file.Prompts()  # before any work
    check_auxiliary(inputs)
    claim_entries(out, "pair", list(OUTPUTS), force)  # the inputs are checked; before any work
    given_recordings = dict(recordings)
    if not any(o.recording == "reference" for o in prompts.objects):  # matched only when an object is found there
        recordings.pop("reference", None)
    seconds, clock = {}, time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        seconds[stage] = round(time.perf_counter() - clock, 2)
        clock = time.perf_counter()

    matched = chain.main(conf["chain"], recordings, work, targets=[r for r in recordings if r != "query"],
                         progress=progress, query_sampling=inputs.query_sampling)
    lap("matching")
    frames = matched.frames
    model = None
    if conf["union"]["warp"] != "homography":
        fq = frames["query"]
        intrinsics = PinholeCamera(*inputs.intrinsics, *fq.source_size).scaled(*fq.size) if inputs.intrinsics else None
        model = reconstruct.main(conf["reconstruct"], matched, work, intrinsics, verbose=verbose)
        lap("colmap")
    views = None
    if model is not None and inputs.source is None and inputs.proposals and inputs.reference is not None:
        coverage_conf = conf["coverage"]

        def describe_reference():  # the chain's frames and features where it matched the reference, else its keyframes
            if "reference" in matched.frames:
                return matched.frames["reference"], matched.features["reference"]
            return chain.describe(conf["chain"], "reference-keyframes", inputs.reference, work,
                                  {"keyframes": coverage_conf["keyframes"]}, progress)

        views = coverage.main(coverage_conf, model, matched, "reference", describe_reference, work)
        lap("coverage")
    source = inputs.source
    propagate_conf = conf["propagate"]
    if source is None and inputs.proposals:
        source = proposals.ProposalSource(conf["proposals"], propagate_conf,
                                          prompts, inputs.segmenter, given_recordings, matched.features, work,
                                          progress, views, matched.retrieval.descriptors)
    elif source is None:
        source = propagate.PromptSource(propagate_conf, prompts, inputs.segmenter,
                                        matched.features, work / "objects", progress)
    tracks = source.tracks(frames)
    lap("tracks")
    prints = inputs.fingerprints
    extra = {"query": str(inputs.query.resolve()), "query_fingerprint": prints["query"],
             "query_frames": given["query"][0],
             "reference": str(inputs.reference.resolve()) if inputs.reference else None,
             "reference_fingerprint": prints["reference"],
             "auxiliary": str(inputs.auxiliary.resolve()), "auxiliary_fingerprint": prints["auxiliary"],
             "prompts": str(inputs.prompts) if inputs.prompts else None, "mask_source": source.name,
             "warp": conf["union"]["warp"], "no_change_frames": sorted(prompts.no_change_frames),
             "proposals": source.record() if isinstance(source, proposals.ProposalSource) else None}
    labels, records = union.main(conf["union"], union.Inputs(matched, model, tracks, prompts.no_change_frames,
                                                          f"annotate pair ({source.name})", extra), out, force)
    lap("union")
    rrd = review.write(out / "review.rrd", matched, model, tracks, records, extra["proposals"], views)
    lap("review")
    summary = {"objects": len(tracks), "frames": len(records),
               "frames_with_change": sum(bool(r["instances"]) for r in records),
               "frames_flagged": sum(bool(r["flags"]) for r in records), "labels": str(labels),
               "coco": str(labels / "coco.json"), "review": str(rrd),
               "reconstruction": reconstruct.summary(model, frames) if model is not None else None,
               "reference_views": views.summary() if views is not None else None,
               "recomputed_objects": getattr(source, "recomputed", None),
               "per_object": {t.id: {"kind": t.kind, "source": t.source, "frames": len(t.masks),
                                     "carried": len(t.carried), "stops": t.stops} for t in tracks},
               "proposals": source.counts() if isinstance(source, proposals.ProposalSource) else None,
               "proposals_model": conf["proposals"]["model"] if isinstance(source, proposals.ProposalSource) else None,
               "seconds": seconds, "inputs_key": inputs_key}
    write_json(out / SUMMARY, summary)  # last: a finished run (what 'annotate batch' skips on a rerun)
    return Result(summary, tracks)


def table(result: dict) -> str:
    lines = [f"{result['objects']} object(s), {result['frames']} query frames labelled, "
             f"{result['frames_with_change']} with change, {result['frames_flagged']} flagged for review"]
    if result.get("proposals") is not None:
        counts = ", ".join(f"{n} {s}" for s, n in result["proposals"].items()) or "none"
        lines.append(f"  proposals (VSCDNet {result.get('proposals_model', 'bundled')}): {counts} (labels.json "
                     "'proposals' lists each, with its box)")
    for oid, o in result["per_object"].items():
        stops = "; ".join(o["stops"]) or "visible to the end"
        carried = f" ({o['carried']} of them carried by the features)" if o["carried"] else ""
        lines.append(f"  object {oid} ({o['kind']}, {o['source']}): masks on {o['frames']} frames{carried}; "
                     f"propagation: {stops}")
    if result["reconstruction"] is not None:
        lines.append("  " + reconstruct.summary_line(result["reconstruction"]))
    if result.get("reference_views") is not None:
        lines.append("  " + coverage.summary_line(result["reference_views"]))
    lines += [f"labels: {result['labels']} (COCO-RLE: {result['coco']})", f"review: {result['review']}  "
              f"(annotate review {Path(result['labels']).parent})"]
    return "\n".join(lines)
