"""The review recording (``review.rrd``, Rerun): per query frame, on one ``frame`` timeline,

    query/image, query/label       the query frame and its label (appeared green, disappeared red;
                                   class 0 transparent), query/boxes: each object's box and id
    query/warped/<id>              a disappeared object's warped mask from every source, before
                                   the majority vote (query/warped/<id>/<k>)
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

from pathlib import Path

import cv2
import numpy as np

from annotator.io.atomic import atomic_file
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

    boxes, classes = [], []
    for oid in (int(v) for v in np.unique(ids) if v):
        ys, xs = np.nonzero(ids == oid)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
        classes.append(oid)
    return rr.Boxes2D(array=np.array(boxes, np.float32).reshape(-1, 4), array_format=rr.Box2DFormat.XYXY,
                      class_ids=classes, labels=[str(c) for c in classes])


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
    sx, sy = query.size[0] / query.source_size[0], query.size[1] / query.source_size[1]
    out: dict[int, list[dict]] = {}
    for c in (record or {}).get("candidates", []):
        if c["recording"] == "query":
            x0, y0, x1, y1 = c["box"]
            click = None if c.get("click") is None else [c["click"][0] * sx, c["click"][1] * sy]
            out.setdefault(c["frame"], []).append(dict(c, box=[x0 * sx, y0 * sy, x1 * sx, y1 * sy], click=click))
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

    query = matched.frames["query"]
    targets = [t for t in ("auxiliary", "reference") if t in matched.matches]
    by_recording = {rec: [t for t in tracks if t.recording == rec] for rec in ("query", *targets)}
    with atomic_file(Path(path)) as tmp:
        stream = rr.RecordingStream("vscd-annotator review")
        stream.save(str(tmp))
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
            ids = rec["ids"]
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
                    warped = rr.SegmentationImage(mask.astype(np.uint8) * oid, opacity=0.3)
                    stream.log(f"query/warped/{oid}/{k}", warped)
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
        stream.flush()
        stream.disconnect()
    return Path(path)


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


def spawn(path: Path) -> None:
    """Open a recording in the Rerun viewer."""
    import subprocess
    import sys

    subprocess.Popen([sys.executable, "-m", "rerun", str(path)])
