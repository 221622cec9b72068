"""End-to-end: warp-and-segment labels on the bundled example, with exact object masks."""

from pathlib import Path

from annotator.io.labels import LabelSet
from pipelines.synthetic import pipeline

EXAMPLE = Path(__file__).parent.parent / "examples" / "pair_0000"


def test_warp_and_segment_labels_score_close_to_the_exact_ground_truth(tmp_path):
    """With perfect segmentation the labels' quality is that of our matching and warps:
    measured frame-wise F1 0.967 on the example. Appeared objects come straight from the query:
    where the truth shows one, the label does; where the label does, the truth has a change (a
    disappeared object may stand in front of it in the all-objects view)."""
    result = pipeline.main(EXAMPLE, tmp_path)
    assert result["f1"] >= 0.9
    labels, gt = LabelSet.open(tmp_path / "labels"), LabelSet.open(EXAMPLE / "gt")
    appeared = [i for i, o in gt.objects.items() if o["kind"] == "appeared"]
    for f in gt.frames:
        lab, truth, changed = labels.instances(f), gt.instances(f), gt.mask(f)
        for oid in appeared:
            assert not ((truth == oid) & (lab != oid)).any()
            assert not ((lab == oid) & ~changed).any()
