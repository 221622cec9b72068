"""``annotate batch pair | score | synth``: many pairs as Ray tasks (local by default, ``--address``
for a cluster). The manifest (README: 'Many pairs') is checked whole before any work."""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
from pathlib import Path

from annotator.cli import options as opt
from annotator.errors import CACHE_ERRORS, InputError

FIELDS = {"name", "ref", "query", "aux", "prompts", "warp", "segmenter", "intrinsics", "stride", "keyframes",
          "proposals", "proposals_model"}
PATHS = ("ref", "query", "aux", "prompts")


def _rows(manifest: Path) -> list[dict]:
    """The manifest's rows as dicts of strings/values: a JSON list (or {"pairs": [...]}) or a CSV with a header."""
    if not manifest.is_file():
        raise InputError(f"{manifest}: no such manifest file")
    try:
        if manifest.suffix.lower() == ".csv":
            with open(manifest, newline="") as f:
                rows = [{k: v for k, v in row.items() if v not in (None, "")} for row in csv.DictReader(f)]
        else:
            rows = json.loads(manifest.read_text())
            rows = rows.get("pairs") if isinstance(rows, dict) else rows
    except (UnicodeDecodeError, json.JSONDecodeError, csv.Error) as e:
        raise InputError(f"{manifest}: not a JSON or CSV manifest ({e}); see the README's 'Many pairs'") from None
    if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) for r in rows):
        raise InputError(f"{manifest}: expected a non-empty list of pairs (objects with ref/query/aux); "
                         "see the README's 'Many pairs'")
    return rows


def _value(parse, value, what: str):
    try:
        return parse(str(value) if not isinstance(value, list) else ",".join(map(str, value)))
    except argparse.ArgumentTypeError as e:
        raise InputError(f"{what}: {e}") from None


def read_manifest(manifest: Path) -> dict:
    """name → ``pipelines.pair.pipeline.Inputs``; paths relative to the manifest's folder; every row checked."""
    from annotator.warps import WARPS
    from pipelines.pair import pipeline
    from vscd_model.build import SHIPPED, require_model_folder

    jobs = {}
    for i, row in enumerate(_rows(manifest), 1):
        name = row.get("name") or (Path(str(row.get("query", ""))).stem or f"pair_{i:04d}")
        where = f"{manifest}: row {i} ({name})"
        unknown = sorted(set(row) - FIELDS)
        if unknown:
            raise InputError(f"{where}: unknown field {unknown[0]!r}; the fields are {', '.join(sorted(FIELDS))}")
        name = _value(opt.folder_name, name, f"{where}: name")
        if name in jobs:
            raise InputError(f"{where}: the name {name!r} is used twice; give each pair its own name")
        missing = [k for k in ("query", "aux") if not row.get(k)]
        if missing:
            raise InputError(f"{where}: no {missing[0]!r}; every pair needs query and aux (ref is optional)")
        paths = {k: (manifest.parent / str(row[k])) if row.get(k) else None for k in PATHS}
        for k, p in paths.items():
            if p is not None and not p.exists():
                raise InputError(f"{where}: {k} {p}: no such file or folder")
        warp = row.get("warp", "auto")
        if warp not in WARPS:
            raise InputError(f"{where}: warp {warp!r}: expected one of {', '.join(WARPS)}")
        segmenter = str(row.get("segmenter", "bundled"))
        if segmenter != "bundled" and not (manifest.parent / segmenter).exists():
            raise InputError(f"{where}: segmenter {segmenter}: no such file or folder ('bundled' or your ONNX export)")
        if row.get("stride") and row.get("keyframes"):
            raise InputError(f"{where}: give stride or keyframes, not both")
        sampling = ({"stride": _value(opt.COUNT, row["stride"], f"{where}: stride")} if row.get("stride") else
                    {"keyframes": _value(opt.COUNT, row["keyframes"], f"{where}: keyframes")} if row.get("keyframes")
                    else None)
        intrinsics = (_value(opt.intrinsics, row["intrinsics"], f"{where}: intrinsics") if row.get("intrinsics")
                      else None)
        proposals = row.get("proposals", True)
        if isinstance(proposals, str) and proposals.lower() in ("true", "false"):
            proposals = proposals.lower() == "true"
        if not isinstance(proposals, bool):
            raise InputError(f"{where}: proposals: expected true or false, got {proposals!r}")
        proposals_model = str(row.get("proposals_model", "bundled"))
        if proposals_model not in SHIPPED:  # a folder, relative to the manifest
            proposals_model = str(manifest.parent / proposals_model)
        try:
            require_model_folder(proposals_model)
        except InputError as e:
            raise InputError(f"{where}: proposals_model: {e}") from None
        inputs = pipeline.Inputs(paths["query"], paths["aux"], paths["ref"], paths["prompts"],
                                 segmenter if segmenter == "bundled" else str(manifest.parent / segmenter),
                                 intrinsics, sampling, proposals=proposals)
        jobs[name] = pipeline.Job(inputs, pipeline.make_conf("default", warp, proposals_model=proposals_model))
        try:
            pipeline.check_auxiliary(inputs)
        except InputError as e:
            raise InputError(f"{where}: {e}") from None
    return jobs


def _pair_columns() -> dict:
    return {"objects": lambda s: str(s["objects"]), "frames": lambda s: str(s["frames"]),
            "changed": lambda s: str(s["frames_with_change"]), "flagged": lambda s: str(s["frames_flagged"])}


def cmd_batch_pair(args) -> int:
    from annotator import batch
    from annotator.io.atomic import claim_entries, recording_interruption, write_json

    jobs = read_manifest(args.manifest)
    inputs = [p for job in jobs.values()
              for p in (job.inputs.query, job.inputs.auxiliary, job.inputs.reference, job.inputs.prompts)]
    opt.check_output(args.out, [args.manifest, *inputs])
    claim_entries(args.out, "batch pair", ["batch.json", *jobs], args.force)
    batch.start_ray(args.address)
    try:
        outcomes = batch.pair(jobs, args.out, args.workers, progress=not args.quiet, force=args.force)
    except batch.Interrupted as e:  # the table of what finished, then the command's one line and exit status
        with recording_interruption():
            write_json(args.out / "batch.json", {"manifest": str(args.manifest.resolve()),
                                                 "pairs": [o.__dict__ for o in e.outcomes]})
        print(batch.table(e.outcomes, _pair_columns()))
        raise e.cause from None
    write_json(args.out / "batch.json", {"manifest": str(args.manifest.resolve()),
                                         "pairs": [o.__dict__ for o in outcomes]})
    print(batch.table(outcomes, _pair_columns()))
    print(json.dumps({"out": str(args.out), "pairs": [{k: v for k, v in o.__dict__.items() if k != "summary"}
                                                      for o in outcomes]}))
    return 1 if any(o.status == "failed" for o in outcomes) else 0


def _labelled_pairs(root: Path) -> tuple[dict[str, Path], list[str]]:
    """name → labels folder of every labelled pair under a ``batch pair`` output folder, and the names of the
    pair folders without labels (failed or unfinished)."""
    if not root.is_dir():
        raise InputError(f"{root}: no such folder; pass the --out folder of 'annotate batch pair'")
    folders = [p for p in sorted(root.iterdir()) if p.is_dir() and not p.name.startswith(".")]
    found = {p.name: p / "labels" for p in folders if (p / "labels" / "labels.json").is_file()}
    if not found:
        raise InputError(f"{root}: no labelled pairs (<pair>/labels/labels.json); run 'annotate batch pair' first")
    try:  # the pairs of the last 'batch pair' run, also those that failed before writing anything
        listed = [p["name"] for p in json.loads((root / "batch.json").read_text())["pairs"]]
    except CACHE_ERRORS:
        listed = []
    return found, sorted(({p.name for p in folders} | set(listed)) - set(found))


def cmd_batch_score(args) -> int:
    from annotator import batch, score
    from annotator.cli.model import predict_conf
    from vscd_model.build import require_model_folder

    require_model_folder(args.model)
    labelled, unlabelled = _labelled_pairs(args.labels)
    for name in unlabelled:
        print(f"{name}: no labels (its 'batch pair' run failed or did not finish); left out of the score")
    if args.out:
        opt.check_output(args.out, [args.labels])
    recordings = batch.recordings_of(labelled, args.recordings)  # every pair checked before any work
    batch.start_ray(args.address)
    conf = predict_conf(args)
    with tempfile.TemporaryDirectory() as tmp:
        pred = args.out or Path(tmp)
        try:
            outcomes = batch.predict(conf, recordings, pred, args.model, args.workers, progress=not args.quiet)
        except batch.Interrupted as e:
            raise e.cause from None
        failed = {o.name: o.error for o in outcomes if o.status == "failed"}
        for name, error in failed.items():
            print(f"{name}: prediction failed: {error}")
        if len(failed) == len(outcomes):
            raise InputError(f"{args.labels}: every prediction failed (see above)")
        result = score.score_set([(labels, pred / name) for name, labels in labelled.items() if name not in failed],
                                 resolution=args.resolution or None)
    result.update(failed_pairs=failed, unlabelled_pairs=unlabelled)
    if not args.json:
        print(score.table(result))
    for r in result["pairs"]:
        r.pop("frame_scores")
    print(json.dumps(result))
    return 1 if failed else 0


def cmd_batch_synth(args) -> int:
    from annotator import batch
    from annotator.cli.data import synth_conf

    opt.check_output(args.out)
    conf = synth_conf(args)
    batch.start_ray(args.address)
    try:
        outcomes = batch.synth(conf, args.out, args.pairs, args.seed, args.workers, args.force, not args.quiet)
    except batch.Interrupted as e:
        raise e.cause from None
    print(batch.table(outcomes, {"changes": lambda s: str(s["changes"]["total"])}))
    print(json.dumps({"out": str(args.out), "pairs": [o.__dict__ for o in outcomes]}))
    return 1 if any(o.status == "failed" for o in outcomes) else 0


def _add_ray(p: argparse.ArgumentParser) -> None:
    p.add_argument("--address", help="an existing Ray cluster: 'auto' (this node's) or ray://HOST:PORT "
                                     "(default: start Ray on this machine)")
    p.add_argument("--workers", type=opt.integer(1, 4096), default=1,
                   help="pairs run at once, sharing the CPUs (default 1: one pair with every core)")


def cmd_bench_batch(args) -> None:
    from annotator import batch
    from annotator.bench import batch as bench

    with opt.work_folder(args.work) as work:
        batch.start_ray(None)  # fails early, with its message, where Ray is missing
        res = bench.main(args.pairs, args.frames, args.workers, args.seed, work, not args.quiet)
    print(bench.table(res))
    print(json.dumps(res))


def add_commands(sub, bench) -> None:
    from annotator.cli.data import add_synth_options

    group = sub.add_parser("batch", help="many pairs as Ray tasks (this machine or a cluster)")
    what = group.add_subparsers(dest="batch", required=True, metavar="WHAT")

    p = what.add_parser("pair", help="annotate pair for every row of a manifest, each into OUT/<name>/",
                        description="Label every pair of the manifest (README: 'Many pairs') exactly as 'annotate "
                                    "pair' does; a failed pair is reported and does not stop the others; a rerun "
                                    "skips finished pairs and redoes failed or interrupted ones.")
    p.add_argument("--manifest", type=Path, required=True, help="JSON or CSV: one row per pair (ref, query, aux, ...)")
    p.add_argument("--out", type=Path, required=True, help="output folder (one sub-folder per pair)")
    opt.add_force(p)
    _add_ray(p)
    p.set_defaults(func=cmd_batch_pair)

    p = what.add_parser("score", help="VSCDNet's predictions for every labelled pair, scored over the set")
    p.add_argument("--labels", type=Path, required=True, help="the --out folder of 'annotate batch pair'")
    p.add_argument("--model", default="bundled", help=opt.VSCD_MODEL_HELP)
    p.add_argument("--out", type=Path, help="keep the predictions here (one sub-folder per pair)")
    opt.add_keyframes(p)
    opt.add_precision(p)
    opt.add_recordings(p)
    p.add_argument("--resolution", type=opt.resolution, default=1024,
                   help="score at this resolution (the paper's 1024; 0 = native)")
    opt.add_json(p)
    _add_ray(p)
    p.set_defaults(func=cmd_batch_score)

    p = what.add_parser("synth", help="annotate synth with one Ray task per pair (the same pairs)")
    p.add_argument("--out", type=Path, required=True, help="output folder (pair_0000, pair_0001, ...)")
    add_synth_options(p)
    opt.add_force(p)
    _add_ray(p)
    p.set_defaults(func=cmd_batch_synth)

    b = bench.add_parser("batch", help="pairs per hour of 'annotate batch pair' for 1, 2, ... workers")
    opt.add_pairs(b, 4)
    b.add_argument("--frames", type=opt.int_range(10, 100_000), default=[60, 70], metavar="LO-HI",
                   help="frames per recording (default 60-70, the example's)")
    b.add_argument("--workers", type=opt.int_list(1, 4096), default=[1, 2], help="worker counts to compare")
    opt.add_seed(b)
    b.add_argument("--work", type=Path, help="keep the generated pairs here (reruns reuse them)")
    b.set_defaults(func=cmd_bench_batch)
