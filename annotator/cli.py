"""The ``annotate`` command line: one subcommand per job, each with its own ``--help``.

Bad input ends with a one-line ``error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from annotator.errors import InputError


def _changes(text: str) -> list[int]:
    """'3-10' or '5' → [lo, hi]."""
    try:
        lo, _, hi = text.partition("-")
        lo, hi = int(lo), int(hi or lo)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or LO-HI, got {text!r}") from None
    if lo < 0 or hi < lo:
        raise argparse.ArgumentTypeError(f"expected 0 <= LO <= HI, got {text!r}")
    return [lo, hi]


def _size(text: str) -> list[int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}") from None
    return [w, h]


def _synth_conf(args):
    from annotator.synth import generate

    return generate.make_conf(args.preset, frames=args.frames, changes=args.changes, size=args.size,
                              format=args.format, viewpoint=args.viewpoint, lighting_change=args.lighting_change,
                              aux_perturbation=args.aux_perturbation, noise_std=args.noise,
                              motion_blur=args.motion_blur, jpeg_quality=args.jpeg_quality)


def cmd_synth(args) -> None:
    from annotator.synth import export, generate

    pairs = generate.main(_synth_conf(args), args.out, pairs=args.pairs, seed=args.seed, progress=not args.quiet)
    print(f"{len(pairs)} pair(s) in {args.out}")
    if args.export_paper:
        export.main(args.out, args.export_paper, progress=not args.quiet)
        print(f"exported to {args.export_paper} (the paper's public code layout)")


def cmd_export_paper(args) -> None:
    from annotator.synth import export

    spaces = export.main(args.data, args.out, split=args.split, progress=not args.quiet)
    print(f"{len(spaces)} space(s) written under {args.out / args.split}")


def cmd_ingest(args) -> None:
    from annotator import ingest

    conf = {"stride": args.stride, "every_s": args.every, "keyframes": args.keyframes, "max_side": args.max_side}
    if all(conf[k] is None for k in ("stride", "every_s", "keyframes")):
        conf["stride"] = 1
    fs = ingest.main({k: v for k, v in conf.items() if v is not None}, args.recording, args.out,
                     name=args.name, fps=args.fps, progress=not args.quiet)
    fps = f"{fs.fps:g} fps" if fs.fps else "no fps"
    print(f"{fs.source}: {fs.source_frames} frames, {fs.source_size[0]}x{fs.source_size[1]}, {fps} -> "
          f"{len(fs)} working frames at {fs.size[0]}x{fs.size[1]} in {fs.root}")


def cmd_bench_synth(args) -> None:
    import tempfile

    from annotator.synth import generate

    conf = _synth_conf(args)
    with tempfile.TemporaryDirectory() as tmp:
        times, frames = [], []
        for i in range(args.pairs):
            t0 = time.perf_counter()
            (pair,) = generate.main(conf, Path(tmp) / str(i), pairs=1, seed=args.seed + i, progress=False)
            times.append(time.perf_counter() - t0)
            meta = json.loads((pair / "meta.json").read_text())
            frames.append(sum(r["frames"] for r in meta["recordings"].values()))
            print(f"pair {i}: {times[-1]:.2f} s for {frames[-1]} frames "
                  f"({1000 * times[-1] / frames[-1]:.1f} ms/frame incl. ground truth and writing)")
    result = {"preset": args.preset, "size": conf["size"], "pairs": args.pairs,
              "seconds_per_pair_mean": round(sum(times) / len(times), 3), "seconds_per_pair_max": round(max(times), 3),
              "ms_per_frame": round(1000 * sum(times) / sum(frames), 2)}
    print(json.dumps(result))


def cmd_train_segmenter(args) -> None:
    from annotator.segment import train

    info = train.main(train.confs[args.conf], args.out, args.cache, progress=not args.quiet)
    print(f"trained in {info['train_seconds']:.0f} s (+{info['render_seconds']:.0f} s rendering); best validation "
          f"IoU {info['best_val_iou_mask0']:.3f}; wrote {args.out}/encoder.onnx, decoder.onnx, model.json")


def cmd_eval_segmenter(args) -> None:
    from annotator.segment import evaluate

    result = evaluate.evaluate_synthetic(args.model, args.seed, args.pairs, args.preset, progress=not args.quiet)
    if args.real:
        real = evaluate.evaluate_real(args.model, args.real / "objects.json", args.real_images, args.overlays)
        result["real_box_iou_mean"] = real["box_iou_mean"]
        result["real_objects"] = real["objects"]
    if not args.json:
        print(f"{result['objects']} objects in {result['frames']} frames ({args.preset}, seeds {args.seed}.."
              f"{args.seed + args.pairs - 1}), model {result['model']} ({result['adapter']} adapter)")
        print(f"  box IoU {result['box_iou']:.3f}   1 click {result['click1_iou']:.3f}   3 clicks {result['click3_iou']:.3f}")
        print(f"  latency: {result['embed_ms']:.1f} ms per embedding, {result['prompt_ms']:.1f} ms per prompt")
        for row in result.get("real_objects", []):
            print(f"  real {row['object']}: box IoU {row['box_iou']:.3f}")
    print(json.dumps(result))


def cmd_eval_matching(args) -> None:
    import tempfile

    from annotator.matching import evaluate
    from annotator.synth import generate

    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        if args.data:
            pairs = sorted(p.parent for p in args.data.glob("*/meta.json"))
            if not pairs:
                raise InputError(f"{args.data}: no generated pairs (no */meta.json)")
        else:
            pairs = generate.main(generate.make_conf(args.preset), work / "pairs", pairs=args.pairs, seed=args.seed,
                                  progress=not args.quiet)
        result = evaluate.main(pairs, work / "matching", progress=not args.quiet)
    result.update(preset=None if args.data else args.preset, seed=None if args.data else args.seed)
    if not args.json:
        for target, acc in result["match_accuracy"].items():
            print(f"query -> {target}: match accuracy {acc:.3f} (flagged {result['flagged'][target]:.1%})")
            for mode, kinds in result["warp_iou"][target].items():
                cells = [f"{k} n={v['n']}" + (f" median {v['median']:.3f} p10 {v['p10']:.3f}" if v["n"] else "")
                         for k, v in kinds.items()]
                print(f"  {mode:18s} " + " | ".join(cells))
    print(json.dumps(result))


def cmd_score(args) -> None:
    import tempfile

    from annotator import score

    with tempfile.TemporaryDirectory() as tmp:
        pred = args.pred
        if pred is None:
            if not (args.model and args.ref and args.query):
                raise InputError("give --pred DIR, or --model with --ref and --query to predict first")
            from vscd_model import predict

            pred = args.out or Path(tmp) / "pred"
            predict.main(dict(predict.confs["default"], keyframes=args.keyframes), args.ref, args.query, pred,
                         args.model, progress=not args.quiet)
        elif args.model or args.ref or args.query:
            raise InputError("--pred scores existing predictions; drop --model/--ref/--query (or drop --pred)")
        result = score.main(args.labels, pred, resolution=args.resolution or None, flag_threshold=args.flag_threshold)
    if not args.json:
        print(score.table(result))
    if not args.frames:
        for r in result["pairs"]:
            r.pop("frame_scores")
    print(json.dumps(result))


def cmd_predict(args) -> None:
    from vscd_model import predict

    conf = dict(predict.confs["default"], keyframes=args.keyframes, threshold=args.threshold, min_area=args.min_area)
    res = predict.main(conf, args.ref, args.query, args.out, args.model, all_frames=args.all_frames,
                       progress=not args.quiet)
    frames = res["frames"]
    changed = sum(f["changed_share"] > 0 for f in frames)
    print(f"{len(frames)} query frames predicted ({len(set(res['query_keyframes']))} keyframes), "
          f"{changed} with change; wrote {args.out}/masks, {args.out}/prob, {args.out}/predictions.json")
    print(json.dumps({"out": str(args.out), "frames": len(frames), "frames_with_change": changed,
                      "query_keyframes": res["query_keyframes"], "reference_keyframes": res["reference_keyframes"]}))


def cmd_train_model(args) -> None:
    from vscd_model import train

    conf = train.confs[args.conf]
    if args.encoder == "sam_vit_b":
        if not args.sam_checkpoint:
            raise InputError("--encoder sam_vit_b needs --sam-checkpoint PATH (sam_vit_b_01ec64.pth)")
        enc = {"name": "sam_vit_b", "checkpoint": str(args.sam_checkpoint.resolve()), "input_size": args.input_size or 1024}
        # SAM's tokens sit at stride 16: one more ×2 decoder step, so the default widths (halving per step)
        heads = dict(conf["model"]["heads"], decoder_widths=None)
        conf = dict(conf, model={"encoder": enc, "heads": heads})
    conf = dict(conf, **{k: v for k, v in (("iters", args.iters), ("lr", args.lr)) if v is not None})
    info = train.main(conf, args.out, args.cache, progress=not args.quiet, init=args.init)
    print(f"trained in {info['train_seconds']:.0f} s (+{info['data_seconds']:.0f} s data); best validation F1 "
          f"{info['best_val_f1']:.3f}; wrote {args.out}/weights.pt, {args.out}/model.json")


def cmd_eval_model(args) -> None:
    import tempfile

    from vscd_model import evaluate

    with tempfile.TemporaryDirectory() as tmp:
        result = evaluate.main(args.model, args.preset, args.seed, args.pairs, args.work or Path(tmp), args.cache,
                               args.keyframes, progress=not args.quiet)
    if not args.json:
        print(evaluate.table(result))
    print(json.dumps(result))


def cmd_bench_model(args) -> None:
    import tempfile

    from annotator.synth import generate
    from vscd_model import benchmark

    with tempfile.TemporaryDirectory() as tmp:
        (pair,) = generate.main(generate.make_conf(args.preset), args.work or Path(tmp), pairs=1, seed=args.seed,
                                progress=not args.quiet)
        res = benchmark.main(args.model, pair / "reference.mp4", pair / "query.mp4", args.keyframes, args.repeats,
                             args.threads)
    print(f"{args.keyframes} keyframes per video at {res['frame_size'][0]}x{res['frame_size'][1]}, "
          f"{res['threads']} threads: prediction {res['predict_median_s']:.2f} s (first call "
          f"{res['predict_first_s']:.2f} s), keyframe decoding {res['decode_s']:.2f} s, peak memory "
          f"{res['peak_rss_mb'] / 1024:.2f} GB")
    print(json.dumps(res))


def cmd_match(args) -> None:
    from annotator.matching import pipeline

    conf = pipeline.confs["default"]
    conf = dict(conf, ingest=dict(conf["ingest"], max_side=args.max_side))
    m = pipeline.main(conf, {"query": args.query, "target": args.target}, args.out, targets=("target",),
                      progress=not args.quiet)
    fq, ft = m.frames["query"], m.frames["target"]
    rows = []
    for fm in m.matches["target"]:
        q, t = fq.source_indices[fm.query], ft.source_indices[fm.target]
        rows.append({"query_frame": q, "target_frame": t, "inliers": fm.inliers, "confidence": fm.confidence,
                     "flagged": fm.flagged, "reason": fm.reason,
                     "neighbourhood": [ft.source_indices[j] for j in fm.neighbourhood]})
        if not args.json:
            flag = f"  FLAGGED: {fm.reason}" if fm.flagged else ""
            print(f"query {q:5d} -> target {t:5d}  inliers {fm.inliers:4d}  confidence {fm.confidence:.2f}{flag}")
    result = {"matches": rows, "flagged": sum(r["flagged"] for r in rows),
              "written": str(args.out / "matches" / "query_to_target.json")}
    if args.reconstruct:
        from annotator.geometry import PinholeCamera
        from annotator.warps import colmap

        intr = None
        if args.intrinsics:
            if len(args.intrinsics) != 4:
                raise InputError(f"--intrinsics takes FX,FY,CX,CY; got {len(args.intrinsics)} numbers")
            intr = PinholeCamera(*args.intrinsics, *fq.source_size).scaled(*fq.size)  # given at source size
        model = colmap.reconstruct(colmap.confs["default"], m, args.out, intr)
        result["reconstruction"] = {"ok": model.ok, "reason": model.reason,
                                    "registered": {r: len(model.poses.get(r, {})) for r in m.frames},
                                    "frames": {r: len(f) for r, f in m.frames.items()},
                                    "camera": model.camera.to_dict() if model.camera else None}
        if not args.json:
            print(f"reconstruction: {model.reason}; registered " + ", ".join(
                f"{r} {len(model.poses.get(r, {}))}/{len(f)}" for r, f in m.frames.items()))
    print(json.dumps(result))


def cmd_bench_matching(args) -> None:
    import tempfile

    from annotator.matching import benchmark

    with tempfile.TemporaryDirectory() as tmp:
        rows = benchmark.main(args.frames, args.size, args.seed, args.work or Path(tmp), progress=not args.quiet)
    for row in rows:
        print(f"{row['frames_per_recording']} frames/recording: "
              + ", ".join(f"{k} {v:.1f} ms/frame" for k, v in row["ms_per_query_frame"].items()))
    print(json.dumps({"matching_benchmark": rows}))


def _add_synth_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pairs", type=int, default=1, help="number of pairs (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed; pair i depends only on (seed, i)")
    p.add_argument("--preset", choices=["default", "hard"], default="default")
    p.add_argument("--frames", type=_changes, metavar="LO-HI", help="frames per recording")
    p.add_argument("--changes", type=_changes, metavar="LO-HI", help="number of changed objects (a relocation counts 2)")
    p.add_argument("--size", type=_size, metavar="WxH", help="resolution, e.g. 320x240")
    p.add_argument("--format", choices=["video", "frames"], help="recordings as mp4 videos or PNG frame folders")
    p.add_argument("--viewpoint", type=float, metavar="0..1", help="how different the reference and query paths are")
    p.add_argument("--lighting-change", type=float, metavar="0..1", help="lighting difference between recordings")
    p.add_argument("--aux-perturbation", type=float, metavar="M", help="auxiliary path offset from the query path (m)")
    p.add_argument("--noise", type=float, metavar="SIGMA", help="sensor noise std in 8-bit levels")
    p.add_argument("--motion-blur", type=float, metavar="0..1", help="shutter fraction of the inter-frame motion")
    p.add_argument("--jpeg-quality", type=int, metavar="Q", help="per-frame compression quality (0 = off)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="annotate", description=(
        "Label video scene change detection data: generate synthetic pairs with exact ground truth, "
        "ingest recordings, segment objects, train and measure the project's models."))
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("synth", help="generate synthetic VSCD pairs with exact ground truth",
                       description="Generate reference/query/auxiliary recordings of procedural rooms with "
                                   "exact change masks, depth, instances and poses.")
    p.add_argument("--out", type=Path, required=True, help="output folder (pair_0000, pair_0001, ...)")
    _add_synth_options(p)
    p.add_argument("--export-paper", type=Path, metavar="ROOT", help="also export to the paper's code layout")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("export-paper", help="export generated pairs to the paper's public code layout")
    p.add_argument("--data", type=Path, required=True, help="folder of generated pairs (or one pair)")
    p.add_argument("--out", type=Path, required=True, help="dataset root to write")
    p.add_argument("--split", default="test", choices=["train", "test"])
    p.set_defaults(func=cmd_export_paper)

    p = sub.add_parser("ingest", help="decode a recording into cached working frames and summarise it",
                       description="Decode a video file or image folder into working frames under "
                                   "OUT/frames/NAME (reused on rerun).")
    p.add_argument("recording", type=Path, help="video file or folder of images")
    p.add_argument("--out", type=Path, required=True, help="output folder (frames cached under OUT/frames/)")
    p.add_argument("--name", help="name of the frame cache (default: the file or folder name)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--stride", type=int, help="keep every N-th frame")
    g.add_argument("--every", type=float, metavar="SECONDS", help="keep one frame every SECONDS")
    g.add_argument("--keyframes", type=int, metavar="T", help="keep T keyframes: linspace(0, L-1, T).round()")
    p.add_argument("--max-side", type=int, default=640, help="working resolution: longest side (0 = as is)")
    p.add_argument("--fps", type=float, help="frame rate of an image folder")
    p.set_defaults(func=cmd_ingest)

    p = sub.add_parser("score", help="score change predictions against labels (the paper's frame-wise F1 and more)",
                       description="Frame-wise F1 as the paper's public code defines it, IoU, precision, recall, "
                                   "false-alarm rate on empty-label frames, flagged-frame hit rate; per pair, "
                                   "overall, and stratified by video length and number of changes when known.")
    p.add_argument("--labels", type=Path, required=True, help="a label folder, a generated pair, or a folder of them")
    p.add_argument("--pred", type=Path, help="the prediction folder (or a folder of them, named as the pairs)")
    p.add_argument("--model", help="predict first with this VSCDNet ('bundled' or a model folder); needs --ref, --query")
    p.add_argument("--ref", type=Path, help="reference video or image folder (with --model)")
    p.add_argument("--query", type=Path, help="query video or image folder (with --model)")
    p.add_argument("--keyframes", type=int, default=32, help="keyframes per video (with --model)")
    p.add_argument("--out", type=Path, help="keep the predictions made with --model here")
    p.add_argument("--resolution", type=int, default=1024, help="score at RxR as the paper does (0 = native)")
    p.add_argument("--flag-threshold", type=float, default=0.005, help="a frame is flagged when this share of it is predicted changed")
    p.add_argument("--frames", action="store_true", help="include per-frame scores in the JSON")
    p.add_argument("--json", action="store_true", help="print only the JSON line")
    p.set_defaults(func=cmd_score)

    p = sub.add_parser("predict", help="predict change masks for the query keyframes with VSCDNet",
                       description="Writes OUT/prob/<frame>.png, OUT/masks/<frame>.png and OUT/predictions.json "
                                   "for every query keyframe (and every query frame with --all-frames).")
    p.add_argument("--ref", type=Path, required=True, help="reference video or image folder")
    p.add_argument("--query", type=Path, required=True, help="query video or image folder")
    p.add_argument("--out", type=Path, required=True, help="output folder (replaced when complete)")
    p.add_argument("--model", default="bundled", help="'bundled' or a folder written by 'annotate train model'")
    p.add_argument("--keyframes", type=int, default=32, help="keyframes per video, linspace(0, L-1, T).round()")
    p.add_argument("--threshold", type=float, help="mask = probability >= threshold (default: the model's, from validation)")
    p.add_argument("--min-area", type=float, help="drop regions smaller than this share of the frame (default: the model's)")
    p.add_argument("--all-frames", action="store_true", help="also predict every other query frame from its nearest keyframe")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("match", help="match every query frame to a frame of another recording",
                       description="Retrieval + geometric verification + temporal consistency; writes "
                                   "OUT/matches/query_to_target.json and prints one line per query frame.")
    p.add_argument("--query", type=Path, required=True, help="query video or image folder")
    p.add_argument("--target", type=Path, required=True, help="auxiliary or reference video or image folder")
    p.add_argument("--out", type=Path, required=True, help="output folder (caches are reused on rerun)")
    p.add_argument("--max-side", type=int, default=640, help="working resolution: longest side")
    p.add_argument("--reconstruct", action="store_true", help="also build the joint COLMAP model (OUT/colmap)")
    p.add_argument("--intrinsics", type=lambda t: [float(x) for x in t.split(",")], metavar="FX,FY,CX,CY",
                   help="pinhole intrinsics at the source resolution (OpenCV pixels); else COLMAP estimates them")
    p.add_argument("--json", action="store_true", help="print only the JSON line")
    p.set_defaults(func=cmd_match)

    p = sub.add_parser("train", help="train the project's own models")
    tsub = p.add_subparsers(dest="train", required=True, metavar="WHAT")
    t = tsub.add_parser("segmenter", help="train the bundled promptable segmenter on generated frames")
    t.add_argument("--out", type=Path, required=True, help="folder for encoder.onnx, decoder.onnx, model.json")
    t.add_argument("--conf", choices=["bundled", "smoke"], default="bundled", help="training settings")
    t.add_argument("--cache", type=Path, default=Path(".cache/segmenter"), help="rendered training frames")
    t.set_defaults(func=cmd_train_segmenter)

    t = tsub.add_parser("model", help="train VSCDNet on generated pairs (train/validation seeds)")
    t.add_argument("--out", type=Path, required=True, help="folder for weights.pt and model.json")
    t.add_argument("--conf", choices=["bundled", "smoke", "smoke-segmenter"], default="bundled", help="training settings")
    t.add_argument("--cache", type=Path, default=Path(".cache/vscd"), help="generated and packed training pairs")
    t.add_argument("--encoder", choices=["small", "sam_vit_b"], default="small", help="frame encoder")
    t.add_argument("--sam-checkpoint", type=Path, help="sam_vit_b_01ec64.pth (with --encoder sam_vit_b; kept frozen)")
    t.add_argument("--input-size", type=int, help="input resolution of the SAM encoder (default 1024)")
    t.add_argument("--init", type=Path, help="continue training from this model folder (same settings)")
    t.add_argument("--iters", type=int, help="training steps (default: the conf's)")
    t.add_argument("--lr", type=float, help="peak learning rate (default: the conf's)")
    t.set_defaults(func=cmd_train_model)

    p = sub.add_parser("eval", help="measure a component against exact ground truth")
    esub = p.add_subparsers(dest="eval", required=True, metavar="WHAT")
    e = esub.add_parser("segmenter", help="box / click IoU and latency on held-out generated frames")
    e.add_argument("--pairs", type=int, default=6)
    e.add_argument("--seed", type=int, default=0, help="first generator seed (must not be a training seed)")
    e.add_argument("--preset", choices=["default", "hard"], default="default")
    e.add_argument("--model", default="bundled", help="'bundled' or a SAM v1 / SAM2 ONNX export (folder or file)")
    e.add_argument("--real", type=Path, help="folder with objects.json + masks, e.g. ../shared/data/real/obchange_masks")
    e.add_argument("--real-images", type=Path, help="root of the real images (default: REAL/../obchange)")
    e.add_argument("--overlays", type=Path, help="save real-image overlays here")
    e.add_argument("--json", action="store_true", help="print only the JSON line")
    e.set_defaults(func=cmd_eval_segmenter)
    e = esub.add_parser("matching", help="frame matching accuracy and warp IoU on generated pairs")
    e.add_argument("--pairs", type=int, default=3)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--preset", choices=["default", "hard"], default="default")
    e.add_argument("--data", type=Path, help="evaluate these generated pairs instead of generating")
    e.add_argument("--work", type=Path, help="keep generated pairs and caches here (reruns reuse them)")
    e.add_argument("--json", action="store_true", help="print only the JSON line")
    e.set_defaults(func=cmd_eval_matching)

    e = esub.add_parser("model", help="VSCDNet, its ablations and the image baseline on held-out generated pairs")
    e.add_argument("--pairs", type=int, default=6)
    e.add_argument("--seed", type=int, default=0, help="generator seed of the test pairs (not a training seed)")
    e.add_argument("--preset", choices=["default", "hard"], default="default")
    e.add_argument("--model", default="bundled", help="'bundled' or a folder written by 'annotate train model'")
    e.add_argument("--keyframes", type=int, default=32)
    e.add_argument("--work", type=Path, help="keep test pairs and predictions here (reruns reuse the pairs)")
    e.add_argument("--cache", type=Path, default=Path(".cache/vscd"), help="validation pairs (baseline tuning)")
    e.add_argument("--json", action="store_true", help="print only the JSON line")
    e.set_defaults(func=cmd_eval_model)

    p = sub.add_parser("bench", help="benchmarks that print figures")
    bsub = p.add_subparsers(dest="bench", required=True, metavar="WHAT")
    b = bsub.add_parser("synth", help="generation time per pair (run under 'taskset -c 0' for one core)")
    _add_synth_options(b)
    b.set_defaults(func=cmd_bench_synth)
    b = bsub.add_parser("matching", help="per-frame matching/warp cost for growing recordings, COLMAP time")
    b.add_argument("--frames", type=lambda s: [int(x) for x in s.split(",")], default=[100, 300, 1000],
                   help="recording lengths, e.g. 100,300,1000")
    b.add_argument("--size", type=_size, default=[640, 480])
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--work", type=Path, help="keep the generated pairs here (reruns reuse them)")
    b.set_defaults(func=cmd_bench_matching)
    b = bsub.add_parser("model", help="VSCDNet prediction time and peak memory for T keyframes per video")
    b.add_argument("--model", default="bundled")
    b.add_argument("--keyframes", type=int, default=32)
    b.add_argument("--preset", choices=["default", "hard"], default="default", help="the generated pair to predict")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--repeats", type=int, default=3)
    b.add_argument("--threads", type=int, default=2)
    b.add_argument("--work", type=Path, help="keep the generated pair here")
    b.set_defaults(func=cmd_bench_model)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "real", None) and not args.real_images:
        args.real_images = args.real.parent / "obchange"
    try:
        args.func(args)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; completed results were kept, partial ones discarded", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
