"""``annotate bench model``: wall time and peak memory of one VSCDNet prediction.

The prediction runs in a fresh Python process so that its peak resident memory (ru_maxrss)
is the prediction's own: model load, keyframe decoding, encoding, matching and decoding.
Reported: seconds for the model pass on T keyframes per video (first call and the median of the
repeats), decoding seconds, the precision it ran in, query frames per second of ``annotate
predict --all-frames`` (``predict.main`` in the same process: decoding, the keyframe pass, every
other query frame from its nearest keyframe, and the PNG writes), and peak RSS."""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def measure(model: str, ref: str, query: str, keyframes: int, repeats: int, threads: int,
            precision: str = "auto") -> dict:
    import torch

    from annotator.io.recording import open_recording
    from vscd_model import predict
    from vscd_model.build import load_model
    from vscd_model.predict import read_keyframes
    from vscd_model.predictor import VSCDPredictor

    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    net, _ = load_model(model)
    load_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, rf = read_keyframes(Path(ref), keyframes)
    _, qf = read_keyframes(Path(query), keyframes)
    decode_s = time.perf_counter() - t0
    predictor = VSCDPredictor(net, precision=precision)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        predictor.predict(rf, qf)
        times.append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        conf = dict(predict.confs["default"], keyframes=keyframes, precision=precision)
        predict.main(conf, Path(ref), Path(query), Path(tmp) / "out", model, all_frames=True, progress=False)
        all_frames_s = time.perf_counter() - t0
    frames = open_recording(Path(query)).num_frames
    return {"keyframes": keyframes, "frame_size": list(qf[0].shape[1::-1]), "threads": threads,
            "precision": predictor.precision,
            "model_load_s": round(load_s, 3), "decode_s": round(decode_s, 3),
            "predict_first_s": round(times[0], 3), "predict_median_s": round(float(np.median(times)), 3),
            "predict_plus_decode_s": round(float(np.median(times)) + decode_s, 3),
            "all_frames": frames, "all_frames_s": round(all_frames_s, 3),
            "all_frames_per_s": round(frames / all_frames_s, 2),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def main(model: str, ref: Path, query: Path, keyframes: int = 32, repeats: int = 3, threads: int = 2,
         precision: str = "auto") -> dict:
    args = json.dumps({"model": str(model), "ref": str(ref), "query": str(query), "keyframes": keyframes,
                       "repeats": repeats, "threads": threads, "precision": precision})
    proc = subprocess.run([sys.executable, "-m", "vscd_model.benchmark", args], capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"benchmark process failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    print(json.dumps(measure(**json.loads(sys.argv[1]))))


def table(res: dict) -> str:
    return (f"{res['keyframes']} keyframes per video at {res['frame_size'][0]}x{res['frame_size'][1]}, "
            f"{res['threads']} threads, {res['precision']}: prediction {res['predict_median_s']:.2f} s (first call "
            f"{res['predict_first_s']:.2f} s), keyframe decoding {res['decode_s']:.2f} s; predict --all-frames "
            f"{res['all_frames_per_s']:.1f} query frames/s ({res['all_frames']} frames in "
            f"{res['all_frames_s']:.1f} s); "
            f"peak memory {res['peak_rss_mb'] / 1024:.2f} GB")
