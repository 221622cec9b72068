"""Automatic change discovery: candidates from VSCDNet's change masks, confirmed over keyframes,
propagated like prompts; a prompts file removes, overrides and corrects proposals; the review and
the labels say what was proposed, confirmed and rejected; scoring VSCDNet on its own proposals says so."""

import json
from pathlib import Path

import numpy as np
from rerun.chunk import RrdReader

from annotator.cli import main as cli
from annotator.eval import labels as eval_labels
from annotator.io.atomic import write_json
from annotator.io.pairs import read_meta
from annotator.label.prompts import Prompts, dump
from annotator.label.proposals import box_iou, regions

EXAMPLE = Path(__file__).parent.parent / "examples" / "pair_0000"
RUN = ["--query", str(EXAMPLE / "query.mp4"), "--aux", str(EXAMPLE / "auxiliary.mp4"), "--ref",
       str(EXAMPLE / "reference.mp4"), "--intrinsics", "277.128,277.128,159.5,119.5", "--warp", "homography"]


def test_regions_of_a_change_map_are_boxes_with_their_mean_probability():
    prob = np.zeros((100, 200), np.float32)
    prob[10:30, 20:60] = 0.9  # 800 px
    prob[70:72, 150:152] = 0.95  # 4 px: below the minimum area
    (box, area, score, pixels), = regions(prob, threshold=0.5, min_area=0.01)
    assert box == (20.0, 10.0, 60.0, 30.0) and area == 800 / 20000 and abs(score - 0.9) < 1e-6
    assert pixels.sum() == 800 and pixels[10:30, 20:60].all()
    assert box_iou(box, (40.0, 10.0, 80.0, 30.0)) == 1 / 3


def _labels(out: Path) -> dict:
    return json.loads((out / "labels" / "labels.json").read_text())


def test_pair_without_prompts_proposes_the_changed_objects_and_a_prompts_file_wins(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(["-q", "pair", *RUN, "--out", str(out)]) == 0
    capsys.readouterr()
    index = _labels(out)
    candidates = index["proposals"]["candidates"]
    objects = {int(k): v for k, v in index["objects"].items()}
    assert objects and all(o["source"].startswith("proposal (vscdnet)") for o in objects.values())
    assert {c["id"] for c in candidates if c["status"] == "confirmed"} == set(objects)
    assert any(c["status"].startswith("rejected") for c in candidates)  # kept for the reviewer
    scored = eval_labels.score_pair(EXAMPLE, out / "labels", [])
    assert scored["object_recall"] >= 0.6 and scored["f1"] >= 0.6  # measured: 0.83 and 0.71

    entities = {chunk.entity_path for chunk in RrdReader(out / "review.rrd").stream()}
    assert "/proposals" in entities and "/query/candidates" in entities

    # a person removes one proposal and boxes a changed object a proposal also found
    removed = min(objects)
    oracle = eval_labels.oracle_prompts(EXAMPLE, read_meta(EXAMPLE))
    found = {g: v for g, v in scored["object_iou"].items() if v >= 0.5}
    person = next(o for o in oracle.objects if str(o.id) in found)
    prompts = tmp_path / "prompts.json"
    write_json(prompts, dump(Prompts([person], remove={removed})))
    assert cli(["-q", "pair", *RUN, "--prompts", str(prompts), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    again = _labels(out)
    status = {c["id"]: c["status"] for c in again["proposals"]["candidates"] if c["id"]}
    assert status[removed] == "removed by the prompts file" and str(removed) not in again["objects"]
    assert again["objects"][str(person.id)]["source"] == "prompt"
    assert any(s.startswith(f"dropped: a person's object is there (id {person.id})") for s in status.values())
    assert summary["recomputed_objects"] == [person.id]  # the proposals' tracks came from their cache

    assert cli(["-q", "score", "--labels", str(out / "labels"), "--model", "bundled", "--ref",
                str(EXAMPLE / "reference.mp4"), "--query", str(EXAMPLE / "query.mp4")]) == 0
    text = capsys.readouterr().out
    assert "biased toward the model" in text
    assert json.loads(text.strip().splitlines()[-1])["pairs"][0]["biased"]
