"""Commands of the matching and warp stages: ``match``, ``eval matching``, ``bench matching``."""

from __future__ import annotations

import json
from pathlib import Path

from annotator.cli import options as opt


def cmd_match(args) -> None:
    from annotator.geometry import PinholeCamera
    from annotator.io.atomic import claim_entries
    from annotator.matching import chain
    from annotator.reconstruction import reconstruct

    opt.check_output(args.out, [args.query, args.target])
    claim_entries(args.out, "match", ["frames", "features", "retrieval", "matches", "colmap"], args.force)
    conf = dict(chain.confs["default"], ingest=dict(chain.confs["default"]["ingest"], max_side=args.max_side))
    m = chain.main(conf, {"query": args.query, "target": args.target}, args.out, targets=("target",),
                      progress=not args.quiet)
    rows = chain.match_rows(m, "target")
    result = {"matches": rows, "flagged": sum(r["flagged"] for r in rows),
              "written": str(args.out / "matches" / "query_to_target.json")}
    if not args.json:
        print(chain.table(rows))
    if args.reconstruct:
        fq = m.frames["query"]
        intr = PinholeCamera(*args.intrinsics, *fq.source_size).scaled(*fq.size) if args.intrinsics else None
        model = reconstruct.main(reconstruct.confs["default"], m, args.out, intr, verbose=args.verbose)
        result["reconstruction"] = reconstruct.summary(model, m.frames)
        if not args.json:
            print(reconstruct.summary_line(result["reconstruction"]))
    print(json.dumps(result))


def cmd_eval_matching(args) -> None:
    from annotator.eval import matching as evaluate

    with opt.work_folder(args.work, [args.data]) as work:
        pairs = opt.held_out_pairs(args, work)
        result = evaluate.main(pairs, work / "matching", progress=not args.quiet)
    result.update(preset=None if args.data else args.preset, seed=None if args.data else args.seed)
    if not args.json:
        print(evaluate.table(result))
    print(json.dumps(result))


def cmd_bench_matching(args) -> None:
    from annotator.bench import matching as benchmark

    with opt.work_folder(args.work) as work:
        rows = benchmark.main(args.lengths, args.size, args.seed, work, progress=not args.quiet)
    print(benchmark.table(rows))
    print(json.dumps({"matching_benchmark": rows}))


def add_commands(sub, evaluate, bench) -> None:
    p = sub.add_parser("match", help="match every query frame to a frame of another recording",
                       description="Retrieval + geometric verification + temporal consistency; writes "
                                   "OUT/matches/query_to_target.json and prints one line per query frame.")
    p.add_argument("--query", type=Path, required=True, help="query video or image folder")
    p.add_argument("--target", type=Path, required=True, help="auxiliary or reference video or image folder")
    p.add_argument("--out", type=Path, required=True, help="output folder (caches are reused on rerun)")
    p.add_argument("--max-side", type=opt.integer(16, opt.MAX_SIDE), default=640,
                   help="working resolution: longest side")
    p.add_argument("--reconstruct", action="store_true", help="also build the joint COLMAP model (OUT/colmap)")
    p.add_argument("--intrinsics", type=opt.intrinsics, metavar="FX,FY,CX,CY",
                   help="pinhole intrinsics at the source resolution (OpenCV pixels); else COLMAP estimates them")
    opt.add_json(p)
    opt.add_force(p)
    p.set_defaults(func=cmd_match)

    e = evaluate.add_parser("matching", help="frame matching accuracy and warp IoU on generated pairs")
    opt.add_held_out_pairs(e, 3)
    e.add_argument("--data", type=Path, help="evaluate these generated pairs instead of generating")
    e.add_argument("--work", type=Path, help="keep generated pairs and caches here (reruns reuse them)")
    opt.add_json(e)
    e.set_defaults(func=cmd_eval_matching)

    b = bench.add_parser("matching", help="per-frame matching/warp cost for growing recordings, COLMAP time")
    b.add_argument("--lengths", type=opt.int_list(10, 100_000), default=[100, 300, 1000],
                   help="recording lengths, e.g. 100,300,1000")
    b.add_argument("--size", type=opt.size, default=[640, 480])
    opt.add_seed(b)
    b.add_argument("--work", type=Path, help="keep the generated pairs here (reruns reuse them)")
    b.set_defaults(func=cmd_bench_matching)
