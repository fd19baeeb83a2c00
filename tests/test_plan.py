import numpy as np

from dtamp import extract_events


def _events(weights):
    return [
        (e.type, e.t, e.robot or (e.source, e.target))
        for e in extract_events(np.asarray(weights, float), 6.0, ["a", "b"], ["o"])
    ]


def test_pick_handover_place():
    w = [[[0, 1, 1, 0, 0, 0]], [[0, 0, 0, 1, 1, 0]]]
    assert _events(w) == [("pick", 1.0, "a"), ("handover", 3.0, ("a", "b")), ("place", 5.0, "b")]


def test_shared_segment_counts_as_one_handover():
    w = [[[1, 0.5, 0, 0, 0, 0]], [[0, 0.5, 1, 1, 1, 1]]]
    assert _events(w) == [("pick", 0.0, "a"), ("handover", 2.0, ("a", "b")), ("place", 6.0, "b")]


def test_place_then_regrasp_by_another_robot():
    w = [[[1, 1, 0, 0, 0, 0]], [[0, 0, 0, 1, 1, 0]]]
    assert _events(w) == [("pick", 0.0, "a"), ("place", 2.0, "a"), ("pick", 3.0, "b"), ("place", 5.0, "b")]


def test_no_weights_no_events():
    assert _events(np.zeros((2, 1, 6))) == []
