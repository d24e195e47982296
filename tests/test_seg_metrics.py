"""eval-seg metrics on hand-made per-query results: exact values."""

import numpy as np
import pytest

from fomtool.evaluation.seg_metrics import QueryResult, beats, mask_iou, per_fo, summarize


def q(fo, present, accepted, iou=0.0, similar=False, image=0):
    return QueryResult(image, fo, present, similar, accepted, iou)


CASES = [
    # present queries: IoU 1.0, 0.6, 0.3 accepted, one with nothing accepted
    q("a", True, True, 1.0),
    q("a", True, True, 0.6),
    q("b", True, True, 0.3),
    q("b", True, False, 0.0),
    # absent: two SimilarFO-negatives (one false positive), two others (one false positive)
    q("a", False, True, similar=True),
    q("a", False, False, similar=True),
    q("b", False, True),
    q("b", False, False),
]


def test_summary_values_are_exact():
    s = summarize(CASES)
    assert s["miou"] == pytest.approx((1.0 + 0.6 + 0.3 + 0.0) / 4)
    assert s["recall"] == 0.5  # IoU 1.0 and 0.6 of 4 present
    assert s["precision"] == 2 / 5  # 2 correct of 5 acceptances (3 present + 2 absent)
    assert s["sim_fpr"] == 0.5
    assert s["fpr"] == 0.5
    assert (s["queries"], s["present_queries"], s["absent_queries"], s["similar_queries"]) == (
        8, 4, 4, 2,
    )  # fmt: skip


def test_iou_of_an_unaccepted_query_counts_zero():
    # a stale IoU on a query with no acceptance must not count
    s = summarize([q("a", True, False, 0.9), q("a", True, True, 0.8)])
    assert s["miou"] == pytest.approx(0.4)
    assert s["recall"] == 0.5
    assert s["precision"] == 1.0


def test_per_fo_and_empty_denominators():
    by = per_fo(CASES)
    assert set(by) == {"a", "b"}
    assert by["a"]["miou"] == pytest.approx(0.8)
    assert by["a"]["recall"] == 1.0
    assert by["a"]["precision"] == 2 / 3
    assert by["b"]["recall"] == 0.0
    assert by["b"]["sim_fpr"] is None  # b has no SimilarFO-negative query
    assert by["b"]["precision"] == 0.0
    empty = summarize([q("a", False, False)])
    assert empty["miou"] is None and empty["recall"] is None and empty["precision"] is None
    assert empty["fpr"] == 0.0


def test_threshold_is_inclusive():
    assert summarize([q("a", True, True, 0.5)])["recall"] == 1.0
    assert summarize([q("a", True, True, 0.4999)])["recall"] == 0.0


def test_mask_iou_and_beats():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2, :2] = True  # 4 px
    b[:2, :3] = True  # 6 px, 4 shared
    assert mask_iou(a, b) == pytest.approx(4 / 6)
    assert mask_iou(None, b) == 0.0
    assert mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 0.0
    good = {"miou": 0.9, "recall": 0.9, "precision": 0.9, "sim_fpr": 0.1}
    bad = {"miou": 0.5, "recall": 0.5, "precision": 0.9, "sim_fpr": 0.3}
    assert beats(good, bad) == {"miou": True, "recall": True, "precision": False, "sim_fpr": True}
