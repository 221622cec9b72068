"""Commands of the promptable segmenter: ``train segmenter``, ``eval segmenter``."""

from __future__ import annotations

import json
from pathlib import Path

from annotator.cli import options as opt


def cmd_train_segmenter(args) -> None:
    from annotator.io.atomic import write_manifest
    from annotator.segment import train

    conf = train.confs[args.conf]
    train.check_init(conf, args.init)
    train.check_real(conf, args.real)
    opt.check_output(args.out, [args.init, args.real], kind="train segmenter", force=args.force)
    info = train.main(conf, args.out, args.cache, progress=not args.quiet, init=args.init, real=args.real)
    write_manifest(args.out, "train segmenter")
    print(f"trained in {info['train_seconds']:.0f} s (+{info['render_seconds']:.0f} s rendering); best validation "
          f"IoU {info['best_val_iou_mask0']:.3f}; wrote {args.out}/encoder.onnx, decoder.onnx, model.json")


def cmd_eval_segmenter(args) -> None:
    from annotator.eval import segmenter as evaluate

    if args.overlays:
        opt.check_output(args.overlays, [args.real, args.real_images, args.real_photos])
    result = evaluate.evaluate_synthetic(args.model, args.seed, args.pairs, args.preset, progress=not args.quiet,
                                         distractors=args.distractors, refine=not args.unrefined)
    if args.real:
        result["real"] = evaluate.evaluate_real(args.model, args.real / "objects.json", args.real_images or
                                                args.real.parent / "obchange", args.overlays, args.distractors,
                                                refine=not args.unrefined)
    if args.real_photos:
        result.update(evaluate.evaluate_photos(args.model, args.real_photos, args.overlays, refine=not args.unrefined))
    if not args.json:
        print(evaluate.table(result, args.preset, args.seed, args.pairs))
    print(json.dumps(result))


def cmd_eval_propagation(args) -> None:
    from annotator.eval import propagation
    from annotator.label import propagate

    if args.overlays:
        opt.check_output(args.overlays, [args.davis])
    conf = propagate.confs[args.conf]
    if args.segment_every is not None:
        conf = dict(conf, segment_every=args.segment_every)
    result = propagation.main(conf, args.model, args.davis, args.cache, args.videos,
                              args.overlays, progress=not args.quiet)
    if not args.json:
        print(propagation.table(result))
    print(json.dumps(result))


def add_commands(train, evaluate) -> None:
    t = train.add_parser("segmenter", help="train the bundled promptable segmenter on generated frames")
    t.add_argument("--out", type=Path, required=True, help="folder for encoder.onnx, decoder.onnx, model.json")
    opt.add_named(t, "--conf", opt.ConfNames("annotator.segment.train"), "bundled", "CONF", "training settings")
    t.add_argument("--init", type=Path, help="the model a fine-tuning conf starts from (a folder this command wrote)")
    t.add_argument("--real", type=Path, help="real photos with masks for a conf that learns from them: a folder with "
                                             "coco128_seg/ and davis2016/ (e.g. ../shared/data/real_train)")
    opt.add_cache(t, "segmenter", "rendered training frames")
    opt.add_force(t)
    t.set_defaults(func=cmd_train_segmenter)

    e = evaluate.add_parser("segmenter", help="box / click IoU and latency on held-out generated frames")
    opt.add_held_out_pairs(e, 6)
    e.add_argument("--model", default="bundled", help="'bundled' or a SAM v1 / SAM2 ONNX export (folder or file)")
    e.add_argument("--real", type=Path,
                   help="folder with objects.json + masks, e.g. ../shared/data/real/obchange_masks")
    e.add_argument("--real-images", type=Path, help="root of the real images (default: REAL/../obchange)")
    e.add_argument("--real-photos", type=Path,
                   help="a real_train folder (coco128_seg/, davis2016/): box IoU on its held-out COCO photos and on "
                        "every DAVIS video's first frame, e.g. ../shared/data/real_train")
    e.add_argument("--overlays", type=Path, help="save real-image overlays here")
    e.add_argument("--distractors", action="store_true",
                   help="copy each object to the frame's far corner first (a same-coloured distractor away from "
                        "the prompt: measures masks leaking off the prompted object)")
    e.add_argument("--unrefined", action="store_true",
                   help="measure without the boundary refinement (annotator.segment.refine) of the post-processing")
    opt.add_json(e)
    e.set_defaults(func=cmd_eval_segmenter)

    p = evaluate.add_parser("propagation", help="J of the tool's propagation through real videos from one box on the "
                                                "first frame (DAVIS)")
    p.add_argument("--davis", type=Path, required=True,
                   help="a DAVIS folder (JPEGImages/<video>/, Annotations/<video>/), e.g. "
                        "../shared/data/real_train/davis2016")
    p.add_argument("--videos", nargs="+", metavar="VIDEO", help="only these videos (default: all)")
    p.add_argument("--model", default="bundled", help="'bundled' or a SAM v1 / SAM2 ONNX export (folder or file)")
    opt.add_named(p, "--conf", opt.ConfNames("annotator.label.propagate"), "default", "CONF", "propagation settings")
    opt.add_segment_every(p)
    p.add_argument("--overlays", type=Path, help="save every 10th frame's overlay here (true outline green, mask red)")
    opt.add_cache(p, "eval-propagation", "the videos' ingested frames and features")
    opt.add_json(p)
    p.set_defaults(func=cmd_eval_propagation)
