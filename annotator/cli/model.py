"""Commands of VSCDNet and of scoring: ``predict``, ``score``, ``train model``, ``eval model``,
``bench model``."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from annotator.cli import options as opt
from annotator.errors import InputError


def predict_conf(args) -> dict:
    """The prediction settings of ``--keyframes`` and ``--precision`` (and ``--threshold`` / ``--min-area`` where
    the command has them)."""
    from vscd_model import predict

    return dict(predict.confs["default"], keyframes=args.keyframes, precision=args.precision,
                threshold=getattr(args, "threshold", None), min_area=getattr(args, "min_area", None))


def cmd_predict(args) -> None:
    from vscd_model import predict
    from vscd_model.build import require_model_folder

    require_model_folder(args.model)
    opt.check_output(args.out, [args.ref, args.query], kind="predict", force=args.force)
    res = predict.main(predict_conf(args), args.ref, args.query, args.out, args.model, all_frames=args.all_frames,
                       progress=not args.quiet, force=args.force)
    frames = res["frames"]
    changed = sum(f["changed_share"] > 0 for f in frames)
    print(f"{len(frames)} query frames predicted ({len(set(res['query_keyframes']))} keyframes), "
          f"{changed} with change; wrote {args.out}/masks, {args.out}/prob, {args.out}/predictions.json")
    unaligned = [f["frame"] for f in frames if f.get("aligned_candidates") == 0]
    if unaligned:
        print(f"{len(unaligned)} keyframes have no reference frame the prior flow could align (no homography; "
              f"their masks are the least trustworthy): {unaligned[:10]}{' ...' if len(unaligned) > 10 else ''}")
    print(json.dumps({"out": str(args.out), "frames": len(frames), "frames_with_change": changed,
                      "unaligned_keyframes": unaligned,
                      "query_keyframes": res["query_keyframes"], "reference_keyframes": res["reference_keyframes"]}))


def _check_score_sources(args) -> None:
    """Either --pred, or --model with --ref and --query (and an optional --out), checked before any work."""
    if args.pred is None and not (args.model and args.ref and args.query):
        raise InputError("give --pred DIR, or --model with --ref and --query to predict first")
    if args.pred is not None and (args.model or args.ref or args.query or args.out):
        raise InputError("--pred scores existing predictions; drop --model/--ref/--query/--out (or drop --pred)")
    if args.model:
        from vscd_model.build import require_model_folder

        require_model_folder(args.model)
    if args.out:
        opt.check_output(args.out, [args.ref, args.query, args.labels], kind="predict", force=args.force)


def cmd_score(args) -> None:
    from annotator import score

    _check_score_sources(args)
    with tempfile.TemporaryDirectory() as tmp:
        pred = args.pred
        if pred is None:
            from vscd_model import predict

            pred = args.out or Path(tmp) / "pred"
            predict.main(predict_conf(args), args.ref, args.query, pred, args.model, progress=not args.quiet,
                         force=args.force)
        result = score.main(args.labels, pred, resolution=args.resolution or None, flag_threshold=args.flag_threshold)
    if not args.json:
        print(score.table(result))
    if not args.per_frame:
        for r in result["pairs"]:
            r.pop("frame_scores")
    print(json.dumps(result))


def cmd_train_model(args) -> None:
    from annotator.io.atomic import write_manifest
    from vscd_model import train

    continued_here = args.init is not None and args.init.resolve() == args.out.resolve()
    opt.check_output(args.out, [] if continued_here else [args.init], kind="train model",
                     force=args.force or continued_here)
    conf = train.make_conf(args.conf, args.encoder, args.sam_checkpoint, args.input_size, args.iters, args.lr)
    train.check_real(conf, args.real)
    info = train.main(conf, args.out, args.cache, progress=not args.quiet, init=args.init, real=args.real)
    write_manifest(args.out, "train model")
    print(f"trained in {info['train_seconds']:.0f} s (+{info['data_seconds']:.0f} s data); best validation F1 "
          f"{info['best_val_f1']:.3f}; wrote {args.out}/weights.pt, {args.out}/model.json")


def cmd_train_calibrate(args) -> None:
    from annotator.io.atomic import foreign_files
    from vscd_model import train
    from vscd_model.build import CARD, require_model_folder

    folder = require_model_folder(args.model)
    if CARD in foreign_files(folder, "train model") and not args.force:
        raise InputError(f"{folder / CARD}: not written by 'annotate train model' here (no manifest of it, as in a "
                         "shipped model's folder); give --force to write the bar into it")
    res = train.calibrate(folder, args.cache, args.real, progress=not args.quiet)
    precision = "none" if res["precision_above"] is None else f"{res['precision_above']:.0%}"
    print(f"bar for a single sighting {res['sighting_score']}: {res['regions_above']} of {res['regions']} validation "
          f"regions reach it, {precision} of them true changes (validation F1 {res['val_f1']}, recorded "
          f"{res['recorded_val_f1']}); wrote {folder / CARD}")
    print(json.dumps(res))


def cmd_eval_model(args) -> None:
    from vscd_model import evaluate

    if args.viewpoint is not None and (args.preset != "backdrop" or args.real or args.no_change):
        raise InputError("--viewpoint goes with --preset backdrop (the held-out real-backdrop pairs); a generated "
                         "preset sets its own")
    if args.no_change:
        if not args.real_train:
            raise InputError("--no-change needs --real-train DIR (the folder holding hope_nochange/)")
        result = evaluate.evaluate_no_change(args.model, args.real_train, args.no_change, args.precision)
        if not args.json:
            print(evaluate.no_change_table(result))
        print(json.dumps(result))
        return
    if args.real:  # the real dev protocol only
        if args.overlays:
            opt.check_output(args.overlays, [args.real, args.real_images])
        result = evaluate.evaluate_real(args.model, args.real / "obchange_masks", args.real_images or
                                        args.real / "obchange", args.overlays, args.precision)
        if not args.json:
            print(evaluate.real_table(result))
        print(json.dumps(result))
        return
    with opt.work_folder(args.work) as work:
        result = evaluate.main(args.model, args.preset, args.seed, args.pairs, work, args.cache,
                               args.keyframes, progress=not args.quiet, precision=args.precision,
                               real=args.real_train, viewpoint=args.viewpoint or 0.0)
    if not args.json:
        print(evaluate.table(result))
    print(json.dumps(result))


def cmd_bench_model(args) -> None:
    from annotator.synth import generate
    from vscd_model import benchmark
    from vscd_model.build import require_model_folder

    require_model_folder(args.model)  # a wrong --model is reported before generating
    with opt.work_folder(args.work) as work:
        (pair,) = generate.main(generate.make_conf(args.preset), work, pairs=1, seed=args.seed,
                                progress=not args.quiet)
        res = benchmark.main(args.model, pair / "reference.mp4", pair / "query.mp4", args.keyframes, args.repeats,
                             args.threads, args.precision)
    print(benchmark.table(res))
    print(json.dumps(res))


def add_commands(sub, train, evaluate, bench) -> None:
    p = sub.add_parser("score", help="score change predictions against labels (the paper's frame-wise F1 and more)",
                       description="Frame-wise F1 as the paper's public code defines it, IoU, precision, recall, "
                                   "false-alarm rate on empty-label frames, flagged-frame hit rate; per pair, "
                                   "overall, and stratified by video length and number of changes when known.")
    p.add_argument("--labels", type=Path, required=True, help="a label folder, a generated pair, or a folder of them")
    p.add_argument("--pred", type=Path, help="the prediction folder (or a folder of them, named as the pairs)")
    p.add_argument("--model",
                   help="predict first with this VSCDNet ('bundled' or a model folder); needs --ref, --query")
    p.add_argument("--ref", type=Path, help="reference video or image folder (with --model)")
    p.add_argument("--query", type=Path, help="query video or image folder (with --model)")
    opt.add_keyframes(p, help="keyframes per video (with --model)")
    opt.add_precision(p)
    p.add_argument("--out", type=Path, help="keep the predictions made with --model here")
    p.add_argument("--resolution", type=opt.resolution, default=1024,
                   help="score at RxR as the paper does (default 1024; 0 = native)")
    p.add_argument("--flag-threshold", type=opt.SHARE, default=0.005,
                   help="a frame is flagged when more than this share of it (0..1) is predicted changed")
    p.add_argument("--per-frame", action="store_true", help="include per-frame scores in the JSON")
    opt.add_force(p)
    opt.add_json(p)
    p.set_defaults(func=cmd_score)

    p = sub.add_parser("predict", help="predict change masks for the query keyframes with VSCDNet",
                       description="Writes OUT/prob/<frame>.png, OUT/masks/<frame>.png and OUT/predictions.json "
                                   "for every query keyframe (and every query frame with --all-frames).")
    p.add_argument("--ref", type=Path, required=True, help="reference video or image folder")
    p.add_argument("--query", type=Path, required=True, help="query video or image folder")
    p.add_argument("--out", type=Path, required=True,
                   help="output folder: new, empty, or an earlier prediction (replaced when complete)")
    p.add_argument("--model", default="bundled", help=opt.VSCD_MODEL_HELP)
    opt.add_keyframes(p)
    opt.add_precision(p)
    p.add_argument("--threshold", type=opt.PROBABILITY,
                   help="mask = probability >= threshold, 0..1 (default: the model's, from validation)")
    p.add_argument("--min-area", type=opt.SHARE,
                   help="drop regions smaller than this share (0..1) of the frame (default: the model's)")
    p.add_argument("--all-frames", action="store_true",
                   help="also predict every other query frame from its nearest keyframe")
    opt.add_force(p)
    p.set_defaults(func=cmd_predict)

    t = train.add_parser("model", help="train VSCDNet on generated pairs (train/validation seeds)")
    t.add_argument("--out", type=Path, required=True, help="folder for weights.pt and model.json")
    opt.add_named(t, "--conf", opt.ConfNames("vscd_model.train"), "bundled", "CONF", "training settings")
    opt.add_cache(t, "vscd", "generated and packed training pairs")
    t.add_argument("--encoder", choices=["small", "sam_vit_b"], default="small",
                   help="frame encoder trained from scratch or loaded (the bundled conf uses the segmenter's)")
    t.add_argument("--sam-checkpoint", type=Path, help="sam_vit_b_01ec64.pth (with --encoder sam_vit_b; kept frozen)")
    t.add_argument("--input-size", type=opt.integer(64, 2048),
                   help="input resolution of the SAM encoder (default 1024)")
    t.add_argument("--init", type=Path, help="continue training from this model folder (same settings, its encoder)")
    t.add_argument("--real", type=Path, metavar="DIR",
                   help="the real training data (redkitchen/, coco128_seg/, davis2016/, hope_nochange/; e.g. "
                        "../shared/data/real_train) for the confs that train on real images")
    t.add_argument("--iters", type=opt.COUNT, help="training steps (default: the conf's)")
    t.add_argument("--lr", type=opt.number(0, 1, lo_open=True), help="peak learning rate (default: the conf's)")
    opt.add_force(t)
    t.set_defaults(func=cmd_train_model)

    c = train.add_parser("calibrate", help="measure a VSCDNet folder's bar for a single sighting (the automatic "
                                           "proposals') on its own validation pairs and write it into its model.json",
                         description="The automatic proposals confirm an object seen once when its mean probability "
                                     "reaches the proposing model's bar: the lowest from which on that model's "
                                     "validation regions are true changes as often (86 %) as the default model's "
                                     "from 0.9 on. 'train model' measures it; this adds it to an older folder. "
                                     "Weights, threshold and minimum region stay.")
    c.add_argument("--model", required=True, help="a folder written by 'annotate train model' (a shipped name "
                                                  "with --force)")
    opt.add_cache(c, "vscd", "generated and packed validation pairs")
    c.add_argument("--real", type=Path, metavar="DIR",
                   help="the real training data (e.g. ../shared/data/real_train), for a model validated on "
                        "real-backdrop pairs")
    opt.add_force(c)
    c.set_defaults(func=cmd_train_calibrate)

    e = evaluate.add_parser("model", help="VSCDNet, its ablations and the image baseline on held-out generated pairs")
    opt.add_held_out_pairs(e, 6)
    e.add_argument("--model", default="bundled", help=opt.VSCD_MODEL_HELP)
    opt.add_keyframes(e)
    e.add_argument("--work", type=Path, help="keep test pairs and predictions here (reruns reuse the pairs)")
    opt.add_cache(e, "vscd", "validation pairs for the baseline's tuning")
    e.add_argument("--real", type=Path, metavar="REAL",
                   help="instead: the real dev protocol, same-view and cross-view, on REAL/obchange_masks "
                        "(e.g. ../shared/data/real)")
    e.add_argument("--real-images", type=Path, help="the ObChange rooms (default: REAL/obchange)")
    e.add_argument("--overlays", type=Path, help="with --real: save each frame's prediction overlays here")
    e.add_argument("--real-train", type=Path, metavar="DIR",
                   help="the real training data folder (e.g. ../shared/data/real_train): the sweep --preset backdrop "
                        "draws its held-out test pairs on, the photo sets of --no-change")
    e.add_argument("--viewpoint", type=opt.PROBABILITY, metavar="0..1",
                   help="with --preset backdrop: test pairs whose references look at the query's surfaces from "
                        "other directions (annotate synth --viewpoint; default 0)")
    e.add_argument("--no-change", choices=["test", "train"],
                   help="instead: the real no-change photo sets (DIR/hope_nochange), the scenes held out of "
                        "training (test) or trained on; the share of query frames with any mark")
    opt.add_precision(e)
    opt.add_json(e)
    e.set_defaults(func=cmd_eval_model)

    b = bench.add_parser("model", help="VSCDNet prediction time and peak memory for T keyframes per video")
    b.add_argument("--model", default="bundled")
    opt.add_keyframes(b)
    opt.add_preset(b, help="the generated pair to predict")
    opt.add_seed(b)
    b.add_argument("--repeats", type=opt.integer(1, 1000), default=3)
    b.add_argument("--threads", type=opt.integer(1, 256), default=2)
    opt.add_precision(b)
    b.add_argument("--work", type=Path, help="keep the generated pair here")
    b.set_defaults(func=cmd_bench_model)
