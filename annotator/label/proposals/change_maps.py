"""Stage: VSCDNet's change maps on the keyframes, the evidence discovery reads, written to
``<out>/change_maps.npz`` (reused while the recordings, the model and the settings are the same).

* **disappeared**: VSCDNet with the *query* recording as reference and the *auxiliary* recording as query marks,
  on auxiliary keyframes, what the query no longer holds (a near-same-view comparison: the auxiliary path replays
  the query's);
* **appeared**: VSCDNet with the reference as reference and the query as query marks, on query keyframes, what
  the reference does not hold (cross-view);
* **veto**: auxiliary → query, on query keyframes: the places of disappeared objects.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from annotator.io.cache import cached_npz, files_key
from annotator.io.recording import fingerprint

ROLES = {"disappeared": ("query", "auxiliary"), "appeared": ("reference", "query")}  # kind -> (reference, query)
VETO = ("auxiliary", "query")  # VSCDNet's query-frame masks hold M_app ∪ M_dis: this run marks the M_dis part


@dataclass
class ChangeMaps:
    """VSCDNet's change probability on the keyframes of each run: ``appeared`` (reference → query, on query
    keyframes), ``disappeared`` (query → auxiliary, on auxiliary keyframes) and ``veto`` (auxiliary → query, on
    query keyframes: the places of disappeared objects); stored as uint8 (probability × 255)."""

    threshold: float  # the model's calibrated mask threshold
    frames: dict[str, list[int]]  # run -> its source keyframes
    probs: dict[str, np.ndarray]  # run -> (keyframes, H, W) uint8
    sighting_score: float | None = None  # the model's calibrated bar for a single sighting (None: not calibrated)

    def on(self, run: str, frame: int) -> np.ndarray | None:
        """The probability map (float) of ``run`` on source ``frame``, or None where it is not a keyframe."""
        if run not in self.frames or frame not in self.frames[run]:
            return None
        return self.probs[run][self.frames[run].index(frame)].astype(np.float32) / 255


def main(conf: dict, recordings: dict[str, Path], out: Path, progress: bool = True) -> ChangeMaps:
    """VSCDNet's runs for the kinds the recordings allow, with the proposals' ``model`` and ``keyframes``. An
    auxiliary that is the reference itself gives no veto run (it would veto everything)."""
    from vscd_model.build import model_dir
    from vscd_model.predictor import resolve_precision

    runs = {kind: roles for kind, roles in ROLES.items() if all(r in recordings for r in roles)}
    if "appeared" in runs and "auxiliary" in recordings and \
            fingerprint(recordings[VETO[0]]) != fingerprint(recordings[ROLES["appeared"][0]]):
        runs["veto"] = VETO
    precision = resolve_precision("auto")  # in the key: bfloat16 and float32 runs differ slightly
    key = [{r: fingerprint(p) for r, p in recordings.items()}, files_key(model_dir(conf["model"]).iterdir()),
           conf["model"], conf["keyframes"], sorted(runs), precision]

    def load(saved) -> ChangeMaps:
        meta = json.loads(str(saved["meta"]))
        return ChangeMaps(meta["threshold"], {r: meta["frames"][r] for r in runs},
                          {r: saved[f"probs_{r}"] for r in runs}, meta.get("sighting_score"))

    def build() -> tuple[ChangeMaps, dict[str, np.ndarray]]:
        from vscd_model.build import load_model, mask_settings
        from vscd_model.predict import predict_pair
        from vscd_model.predictor import VSCDPredictor

        net, info = load_model(conf["model"])
        threshold, _ = mask_settings(info)
        predictor = VSCDPredictor(net, precision=precision)
        frames, probs = {}, {}
        for run, (ref, query) in runs.items():
            pred = predict_pair(predictor, recordings[ref], recordings[query], conf["keyframes"], progress)
            frames[run] = [int(f) for f in pred.query_frames]
            probs[run] = np.round(np.asarray(pred.probs) * 255).astype(np.uint8)
        sighting = info.get("sighting_score")
        meta = json.dumps({"threshold": float(threshold), "frames": frames, "sighting_score": sighting})
        return ChangeMaps(float(threshold), frames, probs, sighting), {"meta": np.array(meta),
                                                            **{f"probs_{r}": v for r, v in probs.items()}}

    return cached_npz(Path(out) / "change_maps.npz", key, load, build)
