"""ICDAR 2015 spotting metrics on hand-made boxes with known answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from textinplace.datasets.layout import LayoutError
from textinplace.evaluation.spotting import (
    GtBox,
    evaluate_spotting,
    load_icdar_folder,
    match_greedy,
    overlaps,
    read_icdar_gt,
    spotting_scores,
    transcription_match,
)

ICDAR_DEV = Path(__file__).resolve().parents[2] / "shared" / "data" / "icdar2015-dev"


def box(x: float, y: float, w: float = 10.0, h: float = 10.0) -> np.ndarray:
    """An axis-aligned quad, clockwise from the top-left corner."""
    return np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], dtype=float)


def gt(x: float, y: float, text: str, w: float = 10.0, h: float = 10.0) -> GtBox:
    return GtBox(box(x, y, w, h), text)


def test_perfect_match() -> None:
    truth = [[gt(0, 0, "EXIT"), gt(50, 0, "B1")]]
    result = evaluate_spotting([[(box(0, 0), "EXIT"), (box(50, 0), "B1")]], truth)
    assert (result["num_gt"], result["num_det"], result["det_tp"], result["e2e_tp"]) == (2, 2, 2, 2)
    assert result["det_hmean"] == result["e2e_hmean"] == 1.0


def test_iou_below_threshold_is_a_miss() -> None:
    # A shift of 4 px on a 10 px box: IoU = 6 / 14 < 0.5.
    result = evaluate_spotting([[(box(4, 0), "EXIT")]], [[gt(0, 0, "EXIT")]])
    assert result["det_tp"] == 0 and result["det_precision"] == 0.0 and result["det_recall"] == 0.0
    # A shift of 2 px: IoU = 8 / 12 >= 0.5.
    assert evaluate_spotting([[(box(2, 0), "EXIT")]], [[gt(0, 0, "EXIT")]])["det_tp"] == 1


def test_threshold_is_inclusive() -> None:
    # Box of width 15 against width 10 at the same origin: IoU = 100 / 150; exactly 2/3.
    iou, _ = overlaps([box(0, 0, 15)], [box(0, 0)])
    assert iou[0, 0] == pytest.approx(2 / 3)
    assert evaluate_spotting([[(box(0, 0, 15), "A")]], [[gt(0, 0, "A")]], iou_threshold=iou[0, 0])["det_tp"] == 1


def test_dont_care_boxes() -> None:
    truth = [[gt(0, 0, "###"), gt(100, 0, "SHOP"), gt(200, 0, "###", w=40)]]
    predictions = [
        [
            (box(0, 0), "whatever"),  # matches a don't care: dropped
            (box(205, 0), "x"),  # inside the wide don't care (IoU 0.25, cover 1.0): dropped
            (box(100, 0), "SHOP"),
            (box(300, 0), "noise"),  # a false positive
        ]
    ]
    result = evaluate_spotting(predictions, truth)
    assert (result["num_gt"], result["num_det"], result["det_tp"], result["e2e_tp"]) == (1, 2, 1, 1)
    assert result["det_recall"] == 1.0 and result["det_precision"] == 0.5


def test_only_dont_care_ground_truth() -> None:
    result = evaluate_spotting([[(box(0, 0), "A")]], [[gt(0, 0, "###")]])
    assert (result["num_gt"], result["num_det"], result["det_hmean"]) == (0, 0, 0.0)


def test_case_insensitive_end_to_end() -> None:
    result = evaluate_spotting([[(box(0, 0), "exit")]], [[gt(0, 0, "EXIT")]])
    assert result["e2e_tp"] == 1 and result["e2e_hmean"] == 1.0


def test_wrong_transcription_counts_for_detection_only() -> None:
    result = evaluate_spotting([[(box(0, 0), "EXlT")]], [[gt(0, 0, "EXIT")]])
    assert result["det_tp"] == 1 and result["e2e_tp"] == 0
    assert result["det_hmean"] == 1.0 and result["e2e_hmean"] == 0.0


def test_one_to_one_greedy_by_iou() -> None:
    # Two detections on one box: the better one matches, the other is a false positive.
    predictions = [[(box(3, 0), "A"), (box(1, 0), "A")]]
    result = evaluate_spotting(predictions, [[gt(0, 0, "A")]])
    assert (result["det_tp"], result["num_det"]) == (1, 2)
    assert match_greedy(np.array([[0.6, 0.9], [0.0, 0.7]]), 0.5) == [(0, 1)]
    assert match_greedy(np.array([[0.9, 0.6], [0.7, 0.0]]), 0.5) == [(0, 0)]
    assert match_greedy(np.array([[0.6, 0.9], [0.7, 0.0]]), 0.5) == [(0, 1), (1, 0)]


def test_empty_predictions_and_images() -> None:
    result = evaluate_spotting([[], []], [[gt(0, 0, "A")], []])
    assert (result["num_images"], result["num_gt"], result["num_det"]) == (2, 1, 0)
    assert result["det_precision"] == result["det_recall"] == result["e2e_hmean"] == 0.0
    with pytest.raises(ValueError, match="prediction lists"):
        evaluate_spotting([[]], [])


def test_counts_aggregate() -> None:
    truth = [[gt(0, 0, "A")], [gt(0, 0, "B"), gt(50, 0, "C")]]
    predictions = [[(box(0, 0), "A")], [(box(0, 0), "x")]]
    whole = evaluate_spotting(predictions, truth)
    parts = [evaluate_spotting([p], [t]) for p, t in zip(predictions, truth)]
    for key in ("num_gt", "num_det", "det_tp", "e2e_tp"):
        assert whole[key] == sum(part[key] for part in parts)
    assert whole["det_recall"] == pytest.approx(2 / 3) and whole["e2e_recall"] == pytest.approx(1 / 3)
    assert spotting_scores(2, 3, 2) == pytest.approx((1.0, 2 / 3, 0.8))


def test_edge_punctuation_rule() -> None:
    assert transcription_match("B1,", "b1")
    assert transcription_match("(EXIT)", "exit")
    assert transcription_match("'SHOP", "Shop")
    assert not transcription_match("EXIT", "exit.")  # only the ground truth loses punctuation
    assert not transcription_match("$8,888", "$8888")  # inner punctuation stays
    assert not transcription_match("..A..", "a")  # one character at each end at most


def test_self_intersecting_quad_does_not_crash() -> None:
    bowtie = np.array([[0, 0], [10, 10], [10, 0], [0, 10]], dtype=float)
    iou, cover = overlaps([bowtie], [box(0, 0)])  # made valid: two triangles of 25 px each
    assert iou[0, 0] == pytest.approx(0.5) and cover[0, 0] == pytest.approx(1.0)


def test_read_gt_with_bom_and_commas(tmp_path: Path) -> None:
    path = tmp_path / "gt_img_1.txt"
    text = (
        "\ufeff377,117,463,117,465,130,378,130,Genaxis Theatre\r\n10,1,20,1,20,9,10,9,$8,888\n\n5,5,9,5,9,9,5,9,###\n"
    )
    path.write_bytes(text.encode("utf-8"))
    boxes = read_icdar_gt(path)
    assert [b.text for b in boxes] == ["Genaxis Theatre", "$8,888", "###"]
    assert [b.dont_care for b in boxes] == [False, False, True]
    np.testing.assert_array_equal(boxes[0].quad, [[377, 117], [463, 117], [465, 130], [378, 130]])


def test_read_gt_bad_line(tmp_path: Path) -> None:
    path = tmp_path / "gt.txt"
    path.write_text("1,2,3,4,5,6,7,8,ok\n1,2,3,x,5,6,7,8,bad\n", encoding="utf-8")
    with pytest.raises(ValueError, match="line 2"):
        read_icdar_gt(path)
    path.write_text("1,2,3,4\n", encoding="utf-8")
    with pytest.raises(ValueError, match="line 1"):
        read_icdar_gt(path)


def test_load_icdar_folder(tmp_path: Path) -> None:
    with pytest.raises(LayoutError, match="images"):
        load_icdar_folder(tmp_path)
    (tmp_path / "images").mkdir()
    (tmp_path / "gts").mkdir()
    with pytest.raises(LayoutError, match="no images"):
        load_icdar_folder(tmp_path)
    for n in (10, 2):
        (tmp_path / "images" / f"img_{n}.jpg").write_bytes(b"")
        (tmp_path / "gts" / f"gt_img_{n}.txt").write_text("", encoding="utf-8")
    assert [image.name for image, _ in load_icdar_folder(tmp_path)] == ["img_2.jpg", "img_10.jpg"]
    (tmp_path / "images" / "img_3.jpg").write_bytes(b"")
    with pytest.raises(LayoutError, match="gt_img_3.txt"):
        load_icdar_folder(tmp_path)


@pytest.mark.skipif(not ICDAR_DEV.is_dir(), reason=f"real data absent: {ICDAR_DEV}")
def test_real_ground_truth_scores_itself() -> None:
    pairs = load_icdar_folder(ICDAR_DEV)
    truths = [read_icdar_gt(gt_path) for _, gt_path in pairs]
    predictions = [[(b.quad, b.text) for b in truth if not b.dont_care] for truth in truths]
    result = evaluate_spotting(predictions, truths)
    assert len(pairs) == 250
    assert result["num_gt"] == result["num_det"] == result["det_tp"] == result["e2e_tp"] > 0
    assert result["e2e_hmean"] == 1.0
