"""Stage: generate synthetic VSCD pairs with exact ground truth (``annotate synth``).

Each pair is one procedural room in two states (reference, query) plus the auxiliary state
(every object of both), recorded along three camera paths. Ground truth for query frame t is
the set of pixels where the surface seen from the query camera *in the auxiliary state* belongs
to a changed object, which makes occlusion exact (the paper's definition).

Pair folder (see the README):

    meta.json                      configuration, seed, object table, lighting, paths
    reference.mp4 query.mp4 auxiliary.mp4    (or reference/000000.png ... with format=frames)
    gt/labels.json gt/masks/ gt/instances/   the change labels, in annotate pair's layout
    gt/cameras.json                intrinsics and per-frame cam_from_world of every recording
    gt/depth/<rec>/000000.png      uint16 depth in millimetres (0 = none)
    gt/instance/<rec>/000000.png   uint16 instance ids (objects 1-255, structure >= 1000)
  where <rec> is reference, query, auxiliary, or query_auxiliary_state (the auxiliary state
  seen along the query path: the render the labels come from).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from annotator.geometry import PinholeCamera
from annotator.errors import CACHE_ERRORS, InputError
from annotator.io.atomic import atomic_dir, write_json
from annotator.io.labels import LabelWriter
from annotator.synth import backdrop as backdrop_module
from annotator.synth import nuisance, trajectory
from annotator.synth.layout import Room, make_room, populate
from annotator.synth.render import Lighting, SceneGeometry, rasterize, shade
from annotator.synth.writer import RecordingWriter, save_maps

GENERATOR_VERSION = 1
RECORDINGS = ("reference", "query", "auxiliary")

confs = {
    "default": {
        "size": [320, 240], "hfov_deg": 60.0, "fps": 15.0,
        "frames": [60, 120],  # per recording, drawn independently
        "changes": [3, 10], "objects": [12, 30],
        "viewpoint": 0.5, "sweep_deg": 240.0, "aux_perturbation": 0.08,
        "lighting_change": 0.15, "noise_std": 1.0, "motion_blur": 0.0, "jpeg_quality": 0,
        "format": "video",
    },
    "hard": {
        "size": [640, 480], "hfov_deg": 60.0, "fps": 15.0,
        "frames": [120, 200],
        "changes": [15, 25], "objects": [28, 40],
        "viewpoint": 1.0, "sweep_deg": 300.0, "aux_perturbation": 0.15,
        "lighting_change": 1.0, "noise_std": 3.0, "motion_blur": 0.2, "jpeg_quality": 60,
        "format": "video",
    },
    "backdrop": {  # on a real RGB-D sweep (annotate synth --backdrop DIR; annotator.synth.backdrop)
        "size": [320, 240], "fps": 7.5,  # every 4th frame of a 30 fps 7-Scenes sweep
        "frames": [30, 50], "changes": [2, 6], "objects": [4, 8], "heights_m": [0.12, 0.35],
        "lighting_change": 0.15, "noise_std": 1.0, "jpeg_quality": 0, "format": "video",
        "viewpoint": 0.0,  # 0: the reference stretch among those that see the query's surfaces best; 1: wider
        "relight": 0.0,  # a new directional light on the query (0.3 of it on the auxiliary): its shading's strength
        "backdrop": None,  # {"sweep": DIR, "cutouts": DIR, "split": "train" | "test"}, set by make_conf
    },
}


def make_conf(preset: str = "default", backdrop: Path | None = None, cutouts: Path | None = None,
              split: str = "train", **overrides) -> dict:
    """A preset with overrides (None values are ignored); ``backdrop`` (a real RGB-D sweep) selects the
    ``backdrop`` preset, its objects cut from the photos under ``cutouts`` (default: beside the sweep)."""
    if backdrop is not None:
        preset = "backdrop"
    conf = copy.deepcopy(confs[preset])
    conf["preset"] = preset
    unknown = sorted(k for k, v in overrides.items() if v is not None and k not in conf)
    if unknown:
        raise InputError(f"{', '.join(unknown)}: not a setting of the {preset!r} preset")
    conf.update({k: v for k, v in overrides.items() if v is not None})
    if preset == "backdrop":
        if backdrop is None:
            raise InputError("the backdrop preset draws on a real RGB-D sweep: give --backdrop DIR "
                             "(e.g. ../shared/data/real_train/redkitchen)")
        backdrop = Path(backdrop).resolve()
        cutouts = Path(cutouts).resolve() if cutouts is not None else backdrop.parent
        backdrop_module.read_sweep(backdrop)  # both refused here, before any work, when they are not what is read
        backdrop_module.cutout_sources(cutouts, "train")
        conf["backdrop"] = {"sweep": str(backdrop), "cutouts": str(cutouts), "split": split,
                            "version": backdrop_module.BACKDROP_VERSION}
    return conf


def pair_seed(seed: int, index: int) -> np.random.SeedSequence:
    """Pair ``index`` of a run with ``seed`` is the same whatever --pairs is."""
    return np.random.SeedSequence([int(seed), int(index)])


# per preset, settings added after its pairs were cached: hashed only when set otherwise
LATER_SETTINGS = {"backdrop": {"relight": 0.0, "viewpoint": 0.0}}


def _conf_hash(conf: dict, seed: int, index: int) -> str:
    later = LATER_SETTINGS.get(conf.get("preset"), {})
    conf = {k: v for k, v in conf.items() if k not in later or v != later[k]}
    blob = json.dumps({"conf": conf, "seed": seed, "index": index, "v": GENERATOR_VERSION}, sort_keys=True)
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


@dataclasses.dataclass
class PairScene:
    """Everything that defines one pair before rendering (rebuildable from conf, seed, index)."""

    room: Room
    camera: PinholeCamera
    paths: dict[str, trajectory.PathSpec]
    poses: dict[str, np.ndarray]  # recording -> (n, 4, 4) cam_from_world
    lights: dict[str, Lighting]


def _seen_by(camera: PinholeCamera, poses: np.ndarray, max_depth: float = 4.5):
    """``seen(xyz)``: the point is well inside the view of at least 5% of the frames."""
    R, t = poses[:, :3, :3], poses[:, :3, 3]
    need = max(1, int(np.ceil(0.05 * len(poses))))

    def seen(p: np.ndarray) -> bool:
        pc = R @ p + t
        z = pc[:, 2]
        x = camera.fx * pc[:, 0] / np.maximum(z, 1e-6)
        y = camera.fy * pc[:, 1] / np.maximum(z, 1e-6)
        ok = (z > 0.3) & (z < max_depth) & (np.abs(x) < 0.4 * camera.width) & (np.abs(y) < 0.4 * camera.height)
        return int(ok.sum()) >= need

    return seen


def build_scene(conf: dict, seed: int, index: int) -> PairScene:
    rng = np.random.default_rng(pair_seed(seed, index))
    room = make_room(rng)
    camera = PinholeCamera.from_fov(*conf["size"], conf["hfov_deg"])
    ref_path = trajectory.random_path(rng, room.size, conf["sweep_deg"])
    query_path = trajectory.varied_path(rng, ref_path, conf["viewpoint"], room.size)
    aux_path = dataclasses.replace(query_path, speed_wobble=float(rng.uniform(0, 0.5)),
                                   phase=float(rng.uniform(0, 2 * np.pi)))
    lo, hi = conf["frames"]
    n = {r: int(rng.integers(lo, hi + 1)) for r in RECORDINGS}
    poses = {"reference": trajectory.poses(ref_path, n["reference"]),
             "query": trajectory.poses(query_path, n["query"]),
             "auxiliary": trajectory.poses(aux_path, n["auxiliary"], conf["aux_perturbation"], rng)}
    populate(rng, conf, room, _seen_by(camera, poses["query"]), _seen_by(camera, poses["reference"]))
    light_ref = nuisance.random_lighting(rng, room.size, None, 0.0)
    light_query = nuisance.random_lighting(rng, room.size, light_ref, conf["lighting_change"])
    lights = {"reference": light_ref, "query": light_query,
              "auxiliary": nuisance.random_lighting(rng, room.size, light_query, 0.3 * conf["lighting_change"])}
    return PairScene(room, camera, {"reference": ref_path, "query": query_path, "auxiliary": aux_path}, poses, lights)


def _generate_pair(conf: dict, seed: int, index: int, out: Path, progress: bool) -> dict:
    scene = build_scene(conf, seed, index)
    room, camera, poses, lights = scene.room, scene.camera, scene.poses, scene.lights
    gt = out / "gt"
    for rec in (*RECORDINGS, "query_auxiliary_state"):
        (gt / "depth" / rec).mkdir(parents=True)
        (gt / "instance" / rec).mkdir(parents=True)
    changed = room.changed_ids
    labels = LabelWriter(gt, tuple(conf["size"]),
                         {i: {"kind": k, "label": f"object {i}"} for i, k in changed.items()},
                         source=f"synthetic ground truth (annotate synth, seed {seed}, pair {index})")
    only_in_aux = SceneGeometry(room.objects_only_in_auxiliary("query"))
    changed_lut = np.zeros(65536, np.uint8)
    for i in changed:
        changed_lut[i] = i
    noise_rng = np.random.default_rng(pair_seed(seed, index).spawn(1)[0])
    recordings = {}
    for rec in RECORDINGS:
        geometry = SceneGeometry(room.solids(rec))
        writer = RecordingWriter(out, rec, conf["format"], conf["fps"], tuple(conf["size"]))
        P = poses[rec]
        for i in tqdm(range(len(P)), desc=f"pair {index:04d} {rec}", leave=False, disable=not progress):
            buf = rasterize(camera, P[i], geometry)
            rgb = shade(buf, camera, P[i], room.textures, lights[rec])
            if conf["motion_blur"] > 0 and i + 1 < len(P):
                rgb = nuisance.motion_blur(rgb, camera, P[i], P[i + 1], buf.depth, conf["motion_blur"])
            writer.write(nuisance.sensor(rgb, noise_rng, conf["noise_std"], conf["jpeg_quality"]))
            save_maps(gt, rec, i, buf.depth, buf.instance)
            if rec == "query":  # composite the auxiliary-only objects: the all-objects view
                rasterize(camera, P[i], only_in_aux, into=buf)
                save_maps(gt, "query_auxiliary_state", i, buf.depth, buf.instance)
                labels.add(i, changed_lut[buf.instance])
        writer.close()
        recordings[rec] = {"path": writer.path.name, "frames": len(P), "fps": conf["fps"],
                           "lighting": lights[rec].to_dict(), "path_spec": scene.paths[rec].to_dict()}
    labels.close()
    write_json(gt / "cameras.json", {"camera": camera.to_dict(),
                                     "convention": "cam_from_world, OpenCV axes, world z up",
                                     **{rec: poses[rec].round(8).tolist() for rec in RECORDINGS}})
    kinds = list(changed.values())
    relocations = sum(1 for o in room.objects if o.twin is not None) // 2
    return {
        "generator": f"vscd-annotator synth v{GENERATOR_VERSION}", "seed": seed, "pair": index,
        "conf": conf, "conf_hash": _conf_hash(conf, seed, index),
        "size": conf["size"], "camera": camera.to_dict(), "room_size": room.size.round(4).tolist(),
        "recordings": recordings,
        "changes": {"requested": room.changes_requested, "total": len(changed), "appeared": kinds.count("appeared"),
                    "disappeared": kinds.count("disappeared"), "relocations": relocations},
        "objects": [o.record() for o in room.objects],
    }


def _is_done(final: Path, conf: dict, seed: int, index: int) -> bool:
    try:
        return json.loads((final / "meta.json").read_text()).get("conf_hash") == _conf_hash(conf, seed, index)
    except CACHE_ERRORS:
        return False


def check_pair_folders(conf: dict, out_dir: Path, pairs: int, seed: int, force: bool = False) -> list[int]:
    """The indices of the pairs still to generate; a pair folder that holds anything else (a pair made
    with other settings, a user's files) is refused before any work, unless ``force``."""
    todo = [i for i in range(pairs) if not _is_done(Path(out_dir) / f"pair_{i:04d}", conf, seed, i)]
    for i in todo:
        if (Path(out_dir) / f"pair_{i:04d}").exists() and not force:
            raise InputError(f"{Path(out_dir) / f'pair_{i:04d}'}: holds a pair made with other settings or files "
                             "'annotate synth' did not write; give another --out, or add --force to replace it")
    return todo


def generate_one(conf: dict, out_dir: Path, seed: int, index: int, force: bool = False,
                 progress: bool = False) -> Path:
    """Pair ``index`` of ``seed`` into ``out_dir/pair_<index>`` (kept when already complete)."""
    final = Path(out_dir) / f"pair_{index:04d}"
    if _is_done(final, conf, seed, index):
        return final
    t0 = time.perf_counter()
    with atomic_dir(final, "synth", force) as tmp:
        if conf["preset"] == "backdrop":
            meta = {"generator": f"vscd-annotator synth backdrop v{backdrop_module.BACKDROP_VERSION}", "seed": seed,
                    "pair": index, "conf": conf, "conf_hash": _conf_hash(conf, seed, index),
                    **backdrop_module.generate_pair(conf, pair_seed(seed, index), tmp, progress,
                                                    f"synthetic ground truth on a real backdrop (annotate synth "
                                                    f"--backdrop, seed {seed}, pair {index})")}
        else:
            meta = _generate_pair(conf, seed, index, tmp, progress)
        write_json(tmp / "meta.json", meta)
    if progress:
        c = meta["changes"]
        print(f"{final}: {c['total']} changes ({c['appeared']} appeared, {c['disappeared']} disappeared), "
              f"frames {[r['frames'] for r in meta['recordings'].values()]}, {time.perf_counter() - t0:.1f} s",
              file=sys.stderr)  # progress, like the bars: stdout stays the command's result (--json: one line)
    return final


def main(conf: dict, out_dir: Path, pairs: int = 1, seed: int = 0, progress: bool = True,
         force: bool = False) -> list[Path]:
    """Generate ``pairs`` pair folders ``out_dir/pair_0000 ...``; existing complete pairs made
    with the same configuration and seed are kept (a rerun does no work)."""
    for index in check_pair_folders(conf, out_dir, pairs, seed, force):
        generate_one(conf, out_dir, seed, index, force, progress)
    return [Path(out_dir) / f"pair_{index:04d}" for index in range(pairs)]
