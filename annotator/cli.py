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
        "ingest recordings."))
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

    p = sub.add_parser("bench", help="benchmarks that print figures")
    bsub = p.add_subparsers(dest="bench", required=True, metavar="WHAT")
    b = bsub.add_parser("synth", help="generation time per pair (run under 'taskset -c 0' for one core)")
    _add_synth_options(b)
    b.set_defaults(func=cmd_bench_synth)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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
