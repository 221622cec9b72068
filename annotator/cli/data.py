"""Commands that make or read recordings: ``synth``, ``export-paper``, ``ingest``, ``bench synth``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from annotator.cli import options as opt
from annotator.errors import InputError


def synth_conf(args):
    from annotator.synth import generate

    backdrop = getattr(args, "backdrop", None)
    if backdrop is None and (getattr(args, "cutouts", None) or getattr(args, "split", None)
                             or getattr(args, "relight", None) is not None):
        raise InputError("--cutouts, --split and --relight go with --backdrop DIR (a real RGB-D sweep)")
    if backdrop is not None and args.preset not in ("default", "backdrop"):
        raise InputError(f"--preset {args.preset} makes procedural rooms; --backdrop DIR draws on a real sweep: "
                         "give one of them")
    return generate.make_conf(args.preset, backdrop=backdrop, cutouts=getattr(args, "cutouts", None),
                              split=getattr(args, "split", None) or "train", frames=args.frames,
                              changes=args.changes, size=args.size, format=args.format, viewpoint=args.viewpoint,
                              lighting_change=args.lighting_change, aux_perturbation=args.aux_perturbation,
                              noise_std=args.noise, motion_blur=args.motion_blur, jpeg_quality=args.jpeg_quality,
                              relight=getattr(args, "relight", None))


def cmd_synth(args) -> None:
    from annotator.synth import export, generate

    opt.check_output(args.out)
    if args.export_paper:
        opt.check_output(args.export_paper, [args.out])
    pairs = generate.main(synth_conf(args), args.out, pairs=args.pairs, seed=args.seed, progress=not args.quiet,
                          force=args.force)
    print(f"{len(pairs)} pair(s) in {args.out}")
    if args.export_paper:
        export.main(export.generated_spaces(args.out), args.export_paper, progress=not args.quiet, force=args.force)
        print(f"exported to {args.export_paper} (the paper's public code layout)")


def cmd_export_paper(args) -> None:
    from annotator.synth import export

    if args.data and (args.ref or args.query or args.recordings):
        raise InputError("--ref, --query and --recordings go with --labels (generated pairs name their own)")
    opt.check_output(args.out, [args.data or args.labels, args.ref, args.query])
    spaces = (export.generated_spaces(args.data) if args.data else
              [export.labelled_space(args.labels, args.ref, args.query, args.recordings)])
    spaces = export.main(spaces, args.out, split=args.split, progress=not args.quiet, force=args.force)
    print(f"{len(spaces)} space(s) written under {args.out / args.split}")


def cmd_ingest(args) -> None:
    from annotator import ingest

    opt.check_output(args.out, [args.recording])
    conf = {"stride": args.stride, "every_s": args.every, "keyframes": args.keyframes, "max_side": args.max_side}
    if all(conf[k] is None for k in ("stride", "every_s", "keyframes")):
        conf["stride"] = 1
    fs = ingest.main({k: v for k, v in conf.items() if v is not None}, args.recording, args.out,
                     name=args.name, fps=args.fps, progress=not args.quiet, force=args.force)
    fps = f"{fs.fps:g} fps" if fs.fps else "no fps"
    print(f"{fs.source}: {fs.source_frames} frames, {fs.source_size[0]}x{fs.source_size[1]}, {fps} -> "
          f"{len(fs)} working frames at {fs.size[0]}x{fs.size[1]} in {fs.root}")


def cmd_bench_synth(args) -> None:
    from annotator.bench import synth as benchmark

    result = benchmark.main(synth_conf(args), args.pairs, args.seed)
    print(benchmark.table(result))
    print(json.dumps(result))


def add_synth_options(p: argparse.ArgumentParser) -> None:
    opt.add_pairs(p, 1)
    opt.add_seed(p, help="random seed; pair i depends only on (seed, i)")
    opt.add_preset(p)
    p.add_argument("--frames", type=opt.int_range(2, 100_000), metavar="LO-HI", help="frames per recording")
    p.add_argument("--changes", type=opt.int_range(0, 200), metavar="LO-HI",
                   help="number of changed objects (a relocation counts 2)")
    p.add_argument("--size", type=opt.size, metavar="WxH", help="resolution, e.g. 320x240")
    p.add_argument("--format", choices=["video", "frames"], help="recordings as mp4 videos or PNG frame folders")
    p.add_argument("--viewpoint", type=opt.PROBABILITY, metavar="0..1",
                   help="how different the reference and query paths are")
    p.add_argument("--lighting-change", type=opt.PROBABILITY, metavar="0..1",
                   help="lighting difference between recordings")
    p.add_argument("--aux-perturbation", type=opt.number(0, 1), metavar="M",
                   help="auxiliary path offset from the query path (0..1 m)")
    p.add_argument("--noise", type=opt.number(0, 64), metavar="SIGMA", help="sensor noise std in 8-bit levels (0..64)")
    p.add_argument("--motion-blur", type=opt.PROBABILITY, metavar="0..1",
                   help="shutter fraction of the inter-frame motion")
    p.add_argument("--jpeg-quality", type=opt.integer(0, 100), metavar="Q",
                   help="per-frame compression quality 1..100 (0 = off)")


def add_commands(sub, bench) -> None:
    p = sub.add_parser("synth", help="generate synthetic VSCD pairs with exact ground truth",
                       description="Generate reference/query/auxiliary recordings of procedural rooms with "
                                   "exact change masks, depth, instances and poses.")
    p.add_argument("--out", type=Path, required=True, help="output folder (pair_0000, pair_0001, ...)")
    add_synth_options(p)
    p.add_argument("--backdrop", type=Path, metavar="DIR",
                   help="draw the changes on a real RGB-D sweep with poses (7-Scenes layout, e.g. "
                        "../shared/data/real_train/redkitchen): real frames, objects cut from real photos")
    p.add_argument("--cutouts", type=Path, metavar="DIR",
                   help="with --backdrop: the real photos with masks to cut objects from (coco128_seg/, "
                        "davis2016/; default: the sweep's parent folder)")
    p.add_argument("--split", choices=["train", "test"],
                   help="with --backdrop: the sweep's training part, or its held-out part with held-out photos "
                        "(default train)")
    p.add_argument("--relight", type=opt.PROBABILITY, metavar="0..1",
                   help="with --backdrop: light the query with a new directional light whose shading follows the "
                        "depth's surfaces (0.3 of it on the auxiliary): its strength (default 0, the sweep's light)")
    p.add_argument("--export-paper", type=Path, metavar="ROOT", help="also export to the paper's code layout")
    opt.add_force(p)
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("export-paper",
                       help="export generated pairs or annotate pair's labels to the paper's code layout")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--data", type=Path, help="folder of generated pairs (or one pair)")
    g.add_argument("--labels", type=Path, help="the labels folder annotate pair wrote (OUT/labels)")
    p.add_argument("--ref", type=Path, help="with --labels: the reference recording (default: the one labels.json "
                                            "names, where it lies beside the labels folder or under --recordings)")
    p.add_argument("--query", type=Path, help="with --labels: the query recording (default: as for --ref)")
    opt.add_recordings(p)
    p.add_argument("--out", type=Path, required=True, help="dataset root to write")
    p.add_argument("--split", default="test", choices=["train", "test"])
    opt.add_force(p)
    p.set_defaults(func=cmd_export_paper)

    p = sub.add_parser("ingest", help="decode a recording into cached working frames and summarise it",
                       description="Decode a video file or image folder into working frames under "
                                   "OUT/frames/NAME (reused on rerun).")
    p.add_argument("recording", type=Path, help="video file or folder of images")
    p.add_argument("--out", type=Path, required=True, help="output folder (frames cached under OUT/frames/)")
    p.add_argument("--name", type=opt.folder_name, help="name of the frame cache (default: the file or folder name)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--stride", type=opt.COUNT, help="keep every N-th frame")
    g.add_argument("--every", type=opt.number(0, None, lo_open=True), metavar="SECONDS",
                   help="keep one frame every SECONDS")
    g.add_argument("--keyframes", type=opt.COUNT, metavar="T",
                   help="keep T keyframes: linspace(0, L-1, T).round(), at most every frame once")
    p.add_argument("--max-side", type=opt.max_side, default=640, help="working resolution: longest side (0 = as is)")
    p.add_argument("--fps", type=opt.number(0, 1000, lo_open=True), help="frame rate of an image folder")
    opt.add_force(p)
    p.set_defaults(func=cmd_ingest)

    b = bench.add_parser("synth", help="generation time per pair (run under 'taskset -c 0' for one core)")
    add_synth_options(b)
    b.set_defaults(func=cmd_bench_synth)
