"""Commands of the labelling job: ``pair``, ``review``, ``eval labels``."""

from __future__ import annotations

import json
from pathlib import Path

from annotator.cli import options as opt
from annotator.errors import InputError, warn


def _check_segmenter(segmenter: str) -> None:
    """Before any work: a segmenter other than the bundled one exists and its graphs are a segmenter's (the job
    loads it only after matching)."""
    if segmenter == "bundled":
        return
    if not Path(segmenter).exists():
        raise InputError(f"{segmenter}: no such segmenter; pass 'bundled' or your ONNX export's folder or file")
    from annotator.segment import load_segmenter

    load_segmenter(segmenter)


def _check_proposals_model(model: str) -> None:
    """Before any work: the VSCDNet the proposals run is a model folder (a shipped name or a path)."""
    from vscd_model.build import require_model_folder

    require_model_folder(model)


def cmd_pair(args) -> None:
    from pipelines.pair import pipeline

    opt.check_output(args.out, [args.ref, args.query, args.aux, args.prompts])
    _check_segmenter(args.segmenter)
    _check_proposals_model(args.proposals_model)
    sampling = {"stride": args.stride} if args.stride else {"keyframes": args.keyframes} if args.keyframes else None
    inputs = pipeline.Inputs(args.query, args.aux, args.ref, args.prompts, args.segmenter, args.intrinsics, sampling,
                             proposals=not args.no_proposals)
    conf = pipeline.make_conf("default", args.warp, restrict_masks=not args.unrestricted_masks,
                              refine_masks=not args.unrefined_masks, proposals_model=args.proposals_model,
                              segment_every=args.segment_every)
    result = pipeline.main(conf, inputs, args.out, progress=not args.quiet, force=args.force,
                           verbose=args.verbose)
    print(pipeline.table(result.summary))
    print(json.dumps(result.summary))
    if args.spawn:  # the labels are written: a viewer that cannot start is a warning, not a failed run
        from annotator.label import review

        try:
            review.spawn(Path(result.summary["review"]))
        except InputError as e:
            warn(str(e))


def cmd_review(args) -> None:
    from annotator.label import review

    path = args.run / "review.rrd" if args.run.is_dir() else args.run
    if not path.is_file():
        raise InputError(f"{args.run}: no review.rrd; pass the --out folder of 'annotate pair'")
    review.spawn(path, args.bind)
    print(f"opened {path} in the Rerun viewer (its server on {args.bind})")


def cmd_eval_labels(args) -> None:
    from annotator.eval import labels

    _check_segmenter(args.segmenter)
    _check_proposals_model(args.proposals_model)
    if args.no_change is not None:
        from annotator.eval import real_labels

        with opt.work_folder(args.work, [args.no_change]) as work:
            result = real_labels.no_change(args.no_change, work / "no_change", args.warp, not args.quiet,
                                           args.segmenter, args.proposals_model)
        for r in result["sets"]:
            print(f"{r['scene']}: {r['frames_with_change']} of {r['frames']} query frames labelled with change")
        print(json.dumps(result))
        return
    if args.real is not None:
        from annotator.eval import real_labels

        if args.mode == "auto+fix":
            raise InputError("--real: --mode auto or oracle (auto+fix needs the exact objects of generated pairs)")
        with opt.work_folder(args.work, [args.real]) as work:
            result = real_labels.main(args.real, work / "real", args.mode, args.warp, not args.quiet, args.segmenter,
                                      args.proposals_model)
        if not args.json:
            print(real_labels.table(result))
        print(json.dumps(result))
        return
    with opt.work_folder(args.work, [args.data]) as work:
        pairs = opt.held_out_pairs(args, work)
        result = labels.main(pairs, work / "runs", args.mode, args.warp, args.segmenter, progress=not args.quiet,
                             proposals_model=args.proposals_model)
    if not args.json:
        print(labels.table(result))
    print(json.dumps(result))


def cmd_bench_pair(args) -> None:
    from annotator.bench import pair

    with opt.work_folder(args.work) as work:
        rows = [pair.main(n, args.size, args.changes, args.seed, args.warp, work, not args.quiet, args.proposals,
                          args.segment_every) for n in args.lengths]
    for row in rows:
        print(pair.table(row))
    print(json.dumps({"pair_benchmark": rows}))


def add_commands(sub, evaluate, bench) -> None:
    p = sub.add_parser("pair", help="label a reference / query / auxiliary triple (warp-and-segment) with a review",
                       description="Match the recordings, propose the changed objects (VSCDNet) and add the "
                                   "prompted ones, segment and propagate each, warp the "
                                   "disappeared ones into the query, and write OUT/labels (masks, instances, "
                                   "labels.json, coco.json) and OUT/review.rrd; caches under OUT/work are reused.")
    p.add_argument("--query", type=Path, required=True, help="query video or image folder")
    p.add_argument("--aux", type=Path, required=True, help="auxiliary recording (every object of both visits)")
    p.add_argument("--ref", type=Path, help="reference recording (for objects no auxiliary frame sees)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--prompts", type=Path, help="the prompts file (README: 'The prompts file')")
    opt.add_warp(p)
    p.add_argument("--segmenter", default="bundled", help="'bundled' or your SAM / SAM2 ONNX export (folder or file)")
    p.add_argument("--intrinsics", type=opt.intrinsics, metavar="FX,FY,CX,CY",
                   help="pinhole intrinsics at the source resolution (else COLMAP estimates them)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--stride", type=opt.COUNT, help="label every N-th query frame (default: every frame)")
    g.add_argument("--keyframes", type=opt.COUNT, metavar="T", help="label T query keyframes: linspace(0, L-1, T)")
    p.add_argument("--no-proposals", action="store_true",
                   help="label only the prompted objects (default: also propose the changed objects with VSCDNet)")
    opt.add_proposals_model(p)
    p.add_argument("--unrestricted-masks", action="store_true",
                   help="keep the segmenter's masks as predicted (default: a box prompt's mask is cut to the box "
                        "+ 5 %%, a click prompt's to the regions holding a positive click); implies "
                        "--unrefined-masks")
    p.add_argument("--unrefined-masks", action="store_true",
                   help="keep the segmenter's mask boundaries (default: moved to the image's edges by GrabCut "
                        "within 3 px)")
    opt.add_segment_every(p)
    p.add_argument("--spawn", action="store_true", help="open the review in the Rerun viewer when done")
    opt.add_force(p)
    p.set_defaults(func=cmd_pair)

    p = sub.add_parser("review", help="open a finished 'annotate pair' run in the Rerun viewer")
    p.add_argument("run", type=Path, help="the --out folder of 'annotate pair' (or its review.rrd)")
    p.add_argument("--bind", default="127.0.0.1",
                   help="address the viewer's server listens on (default 127.0.0.1: this machine only; 0.0.0.0 or "
                        ":: lets other machines connect)")
    p.set_defaults(func=cmd_review)

    e = evaluate.add_parser("labels", help="annotate pair on generated pairs against their exact ground truth")
    opt.add_held_out_pairs(e, 3)
    e.add_argument("--mode", choices=["oracle", "auto", "auto+fix"], default="oracle",
                   help="oracle: one box per changed object, on the frame where it is largest (no proposals); "
                        "auto: no prompts, the proposals only; auto+fix: the automatic run, then one oracle box "
                        "per missed object and the removal of each invented one")
    e.add_argument("--changes", type=opt.int_range(0, 200), metavar="LO-HI",
                   help="changed objects per generated pair (0: no-change pairs, for the false alarms)")
    opt.add_warp(e)
    e.add_argument("--segmenter", default="bundled",
                   help="'bundled' or a SAM / SAM2 ONNX export (folder or file); also for --real and --no-change")
    opt.add_proposals_model(e)
    e.add_argument("--data", type=Path, help="label these generated pairs instead of generating")
    e.add_argument("--real", type=Path, metavar="DIR",
                   help="instead: the real room revisits with object masks (DIR/obchange_masks, DIR/obchange; e.g. "
                        "../shared/data/real), their masked frames scored")
    e.add_argument("--no-change", type=Path, metavar="DIR",
                   help="instead: real no-change photo sets (DIR/<set>/*.jpg, e.g. ../shared/data/real_train/"
                        "hope_nochange), no prompts: the query frames labelled with change (false alarms)")
    e.add_argument("--work", type=Path, help="keep pairs and runs here (reruns reuse them)")
    opt.add_json(e)
    e.set_defaults(func=cmd_eval_labels)

    b = bench.add_parser("pair", help="query frames per second of annotate pair, per stage, and peak memory")
    b.add_argument("--lengths", type=opt.int_list(10, 100_000), default=[100, 300], help="frames per recording")
    b.add_argument("--size", type=opt.size, default=[640, 480])
    b.add_argument("--changes", type=opt.integer(0, 200), default=10, help="changed objects")
    opt.add_warp(b, "homography")
    b.add_argument("--proposals", action="store_true", help="the automatic mode: no prompts, the proposals only")
    opt.add_segment_every(b)
    opt.add_seed(b)
    b.add_argument("--work", type=Path, help="keep the generated pairs here (reruns reuse them)")
    b.set_defaults(func=cmd_bench_pair)
