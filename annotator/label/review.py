"""The review recording (``review.rrd``, Rerun): per query frame, on one ``frame`` timeline,

    query/image, query/label       the query frame and its label (appeared green, disappeared red;
                                   class 0 transparent), query/boxes: each object's box and id
    query/warped/<id>              the outline of a disappeared object's warped mask from every
                                   source, before the majority vote (query/warped/<id>/<k>)
    query/candidates, proposals    the automatic proposals: on their query keyframes their boxes
                                   (confirmed and rejected), the clicks that prompted those whose
                                   box held a part of the object (…/clicks), and a table of every
                                   candidate group
                                   (kind, frames, box, score, evidence, status)
    auxiliary/…, reference/…       the matched frame of each recording with the objects' masks there
    metrics/per_frame/…            match confidence, label area, flag count; metrics/inliers/…:
                                   a reviewer scrolls the time series to the bad frames
    world/…                        with a reconstruction: the 3-D points and every registered
                                   camera of the three recordings; world/reference_views: the
                                   reference's keyframes placed for the proposals' "seen in the
                                   reference" test (where it ran)

with a blueprint that lays this out. ``annotate review DIR`` opens it in the viewer.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

from annotator.boxes import box_of
from annotator.errors import InputError
from annotator.io import USER_CACHE
from annotator.io.atomic import atomic_file
from annotator.label import coco
from annotator.threads import thread_map

APPEARED, DISAPPEARED = (40, 200, 90), (230, 60, 60)
JPEG_QUALITY = 85


def _context(tracks) -> list:
    import rerun as rr

    infos = [rr.AnnotationInfo(0, "unchanged", (0, 0, 0, 0))]
    for t in tracks:
        infos.append(rr.AnnotationInfo(t.id, f"{t.kind} {t.id}" + (f" ({t.label})" if t.label else ""),
                                       APPEARED if t.kind == "appeared" else DISAPPEARED))
    return infos


def _boxes(ids: np.ndarray):
    import rerun as rr

    classes = [int(v) for v in np.unique(ids) if v]
    boxes = [box_of(ids == oid) for oid in classes]
    return rr.Boxes2D(array=np.array(boxes, np.float32).reshape(-1, 4), array_format=rr.Box2DFormat.XYXY,
                      class_ids=classes, labels=[str(c) for c in classes])


def _outlines(mask: np.ndarray, oid: int):
    """A mask's outlines, its holes' too (closed strips through its border pixels' centres; filled together,
    OpenCV's borders give the mask back exactly), in its object's colour: a few hundred bytes where the mask as
    an image is 300 KB a frame, and where the warps of a disappeared object from several sources disagree, each
    one's edge shows."""
    import rerun as rr

    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_SIMPLE)
    strips = [np.concatenate([c[:, 0], c[:1, 0]]).astype(np.float32) + 0.5 for c in contours]
    return rr.LineStrips2D(strips, class_ids=[oid] * len(strips), radii=rr.Radius.ui_points(1.5))


def _blueprint(targets: list[str], has_3d: bool, has_proposals: bool = False):
    import rerun.blueprint as rrb

    views = [rrb.Spatial2DView(origin="query", name="query + label")]
    views += [rrb.Spatial2DView(origin=t, name=f"matched {t} frame") for t in targets]
    right = [rrb.TimeSeriesView(origin="metrics/per_frame", name="match confidence, label area (share), flags"),
             rrb.TimeSeriesView(origin="metrics/inliers", name="verified inliers of the matched frames")]
    if has_3d:
        right.append(rrb.Spatial3DView(origin="world", name="cameras and points"))
    if has_proposals:
        right.append(rrb.TextDocumentView(origin="proposals", name="proposed objects and rejected candidates"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*views), rrb.Vertical(*right)), collapse_panels=True)


def _proposal_table(record: dict) -> str:
    rows = ["| id | kind | seen in | frames | box (source px) | score | evidence | in the reference | status |",
            "|---|---|---|---|---|---|---|---|---|"]
    for c in record["candidates"]:
        evidence = "-" if c.get("evidence") is None else f"{c['evidence']:.2f}"
        shown = {True: "seen", False: "never seen", None: "-"}[c.get("in_reference")]
        rows.append(f"| {c['id'] or '-'} | {c['kind']} | {c['recording']} | {', '.join(map(str, c['frames']))} | "
                    f"{', '.join(f'{v:.0f}' for v in c['box'])} | {c['score']:.2f} | {evidence} | {shown} | "
                    f"{c['status']} |")
    return f"Proposals ({record['method']}, model {record['model']})\n\n" + "\n".join(rows)


def _candidate_boxes(record: dict | None, query) -> dict[int, list[dict]]:
    """Query-keyframe candidates by source frame, boxes (and clicks) scaled to the working frames."""
    out: dict[int, list[dict]] = {}
    for c in (record or {}).get("candidates", []):
        if c["recording"] == "query":
            click = None if c.get("click") is None else list(query.to_working((*c["click"], *c["click"]))[:2])
            out.setdefault(c["frame"], []).append(dict(c, box=list(query.to_working(c["box"])), click=click))
    return out


def _candidates_at(found: list[dict]):
    import rerun as rr

    return rr.Boxes2D(array=np.array([c["box"] for c in found], np.float32).reshape(-1, 4),
                      array_format=rr.Box2DFormat.XYXY,
                      labels=[f"proposed {c['id']}" if c["id"] else "rejected candidate" for c in found],
                      colors=[(255, 210, 0) if c["id"] else (150, 150, 150) for c in found])


def _clicks_at(found: list[dict]):
    """The clicks that prompted proposals instead of their boxes (an appeared region that held a part of its
    object)."""
    import rerun as rr

    clicked = [c for c in found if c.get("click") is not None]
    return rr.Points2D(np.array([c["click"] for c in clicked], np.float32).reshape(-1, 2), radii=3.0,
                       labels=[f"click of {c['id']}" for c in clicked], colors=(255, 210, 0))


def write(path: Path, matched, model, tracks, records: list[dict], proposals: dict | None = None,
          views=None) -> Path:
    """Write the recording to ``path`` (under a temporary name, renamed when complete); ``proposals`` is what
    labels.json says of the automatic proposals, when there were any; ``views`` the reference's placed
    keyframes (``coverage.ViewCoverage``), when they were placed."""
    import rerun as rr

    stream = rr.RecordingStream("vscd-annotator review")
    sink = stream.binary_stream()  # bytes written by Python below: a full disk is an OSError, never a hang
    try:
        _log(stream, matched, model, tracks, records, proposals, views)
    finally:  # also after an error: the stream closed, its bytes taken (else Rerun warns that it drops them)
        stream.disconnect()
        data = sink.read(flush=False) or b""  # once, at the end: reads in between break its offsets (rerun 0.46)
    with atomic_file(Path(path)) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def _log(stream, matched, model, tracks, records: list[dict], proposals: dict | None, views) -> None:
    import rerun as rr

    query = matched.frames["query"]
    targets = [t for t in ("auxiliary", "reference") if t in matched.matches]
    by_recording = {rec: [t for t in tracks if t.recording == rec] for rec in ("query", *targets)}
    stream.send_blueprint(_blueprint(targets, bool(model is not None and model.ok), proposals is not None))
    context = _context(tracks)
    for root in ("query", *targets):
        stream.log(root, rr.AnnotationContext(context), static=True)
    if model is not None and model.ok:
        _log_3d(stream, model, views)
    if proposals is not None:
        stream.log("proposals", rr.TextDocument(_proposal_table(proposals), media_type=rr.MediaType.MARKDOWN),
                   static=True)
    candidates = _candidate_boxes(proposals, query)

    def images(q: int) -> list:
        """Query frame q and its matched frames, read and compressed on a worker thread."""
        return [rr.Image(fs.image(i)).compress(jpeg_quality=JPEG_QUALITY) for fs, i in
                ((query, q), *((matched.frames[t], matched.matches[t][q].target) for t in targets))]

    for (q, rec), (query_image, *target_images) in zip(enumerate(records), thread_map(images, range(len(records)))):
        stream.set_time("frame", sequence=rec["frame"])
        ids = coco.ids_of(rec["instances"], query.source_size)
        if ids.shape[::-1] != tuple(query.size):  # logged at the working resolution, like the frames
            ids = cv2.resize(ids, tuple(query.size), interpolation=cv2.INTER_NEAREST)
        stream.log("query/image", query_image)
        stream.log("query/label", rr.SegmentationImage(ids, opacity=0.5))
        stream.log("query/boxes", _boxes(ids))
        if proposals is not None:
            stream.log("query/candidates", _candidates_at(candidates.get(rec["frame"], [])))
            stream.log("query/candidates/clicks", _clicks_at(candidates.get(rec["frame"], [])))
        for oid, obj in rec["objects"].items():
            for k, mask in enumerate(obj.get("warped", [])):
                stream.log(f"query/warped/{oid}/{k}", _outlines(coco.decode(mask), oid))
        for target, target_image in zip(targets, target_images):
            fm = matched.matches[target][q]
            frames = matched.frames[target]
            stream.log(f"{target}/image", target_image)
            src = np.zeros(frames.size[::-1], np.uint8)
            for t in by_recording[target]:
                if fm.target in t.masks:
                    src[t.masks[fm.target] & (src == 0)] = t.id
            stream.log(f"{target}/masks", rr.SegmentationImage(src, opacity=0.5))
            stream.log(f"metrics/per_frame/{target}_match_confidence", rr.Scalars(fm.confidence))
            stream.log(f"metrics/inliers/{target}", rr.Scalars(fm.inliers))
        stream.log("metrics/per_frame/label_area", rr.Scalars(float((ids > 0).mean())))
        stream.log("metrics/per_frame/flags", rr.Scalars(len(rec["flags"])))


def _log_3d(stream, model, views=None) -> None:
    import rerun as rr

    stream.log("world/points", rr.Points3D(model.points, radii=0.005), static=True)
    cameras = [(f"world/cameras/{rec}/{i:06d}", T) for rec, poses in model.poses.items()
               for i, T in sorted(poses.items())[::5]]  # every fifth camera: enough to see the paths
    if views is not None:
        cameras += [(f"world/reference_views/{i:06d}", T) for i, T in sorted(views.poses.items())]
    cam = model.camera
    for entity, cam_from_world in cameras:
        world_from_cam = np.linalg.inv(cam_from_world)
        stream.log(entity, rr.Transform3D(translation=world_from_cam[:3, 3], mat3x3=world_from_cam[:3, :3]),
                   static=True)
        stream.log(entity, rr.Pinhole(focal_length=[cam.fx, cam.fy], principal_point=[cam.cx, cam.cy],
                                      resolution=[cam.width, cam.height], image_plane_distance=0.05), static=True)


APP_ID = "vscd-annotator review"
VIEWER_SETTINGS = USER_CACHE / "viewer"  # the viewer's config home: its analytics off
LOCAL = "127.0.0.1"
RRD_FOOTER = b"RRF2FOOT"  # a whole .rrd file ends with this and a 4-byte version


def check_recording(path: Path) -> None:
    """Refuse what is not a finished review recording: not a Rerun file, cut short (no footer: a killed or
    broken-off copy), or another program's recording."""
    from rerun.chunk import RrdReader

    with open(path, "rb") as f:
        magic = f.read(4)
        f.seek(max(0, Path(path).stat().st_size - 12))
        trailer = f.read(8)
    if magic != b"RRF2":
        raise InputError(f"{path}: not a Rerun recording; pass the --out folder of 'annotate pair' or its review.rrd")
    if trailer != RRD_FOOTER:
        raise InputError(f"{path}: an incomplete recording (cut short: no footer); run 'annotate pair' again to "
                         "rewrite it")
    try:
        reader = RrdReader(path)
        apps = {r.application_id for r in reader.recordings()}
        for _ in reader.stream():  # read to the end: a truncated file fails here
            pass
    except (RuntimeError, ValueError, OSError) as e:
        raise InputError(f"{path}: an unreadable or incomplete recording ({str(e).splitlines()[0][:160]}); run "
                         "'annotate pair' again to rewrite it") from None
    if APP_ID not in apps:
        raise InputError(f"{path}: a recording of {', '.join(sorted(apps)) or 'nothing'}, not an 'annotate pair' "
                         "review; pass the --out folder of 'annotate pair'")


def _viewer_env() -> dict:
    """The environment of the viewer we start: its own config home with Rerun's analytics disabled (they queue
    usage events under the user's data folder otherwise)."""
    env = dict(os.environ, XDG_CONFIG_HOME=str(VIEWER_SETTINGS))
    if not (VIEWER_SETTINGS / "rerun" / "analytics.json").is_file():
        VIEWER_SETTINGS.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "rerun", "analytics", "disable"], env=env, capture_output=True,
                       check=False, timeout=60)
    return env


def spawn(path: Path, bind: str = LOCAL, wait_s: float = 3.0) -> None:
    """Open a review recording in the Rerun viewer, its server on ``bind`` (this machine only by default); a
    one-line error where no viewer can start (no display) or it stops at once."""
    check_recording(path)
    hint = f"open it where there is a screen with 'rerun {path}', or serve it to a browser with " \
           f"'rerun --serve-web {path}'"
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise InputError(f"{path}: no display here (neither DISPLAY nor WAYLAND_DISPLAY is set) for the Rerun viewer; "
                         f"{hint}")
    viewer = subprocess.Popen([sys.executable, "-m", "rerun", str(path), "--bind", bind], env=_viewer_env(),
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        status = viewer.wait(wait_s)
    except subprocess.TimeoutExpired:  # still running: the viewer is up
        viewer.stderr.close()
        return
    lines = [line.strip() for line in viewer.stderr.read().splitlines() if line.strip()]
    why = lines[-1][:200] if lines else f"exit status {status}"
    raise InputError(f"{path}: the Rerun viewer did not start ({why}); {hint}")
