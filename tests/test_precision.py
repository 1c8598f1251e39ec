"""The maths of when to trust an answer: precision-recall over top-1 scores and the Recall@N curve."""

from __future__ import annotations

import numpy as np
import pytest

from vprdb.evaluate import first_correct_rank, precision_recall, recall_curve


def test_precision_and_recall_fall_as_the_threshold_lets_in_wrong_answers():
    pr = precision_recall(np.array([0.9, 0.8, 0.7, 0.6]), np.array([True, True, False, True]))
    assert pr.thresholds.tolist() == [0.9, 0.8, 0.7, 0.6]
    assert pr.precision.tolist() == [1.0, 1.0, 2 / 3, 3 / 4]
    assert pr.recall.tolist() == [0.25, 0.5, 0.5, 0.75]
    assert pr.recall_at_full_precision == 0.5
    assert pr.average_precision == pytest.approx(0.25 + 0.25 + 0.25 * 0.75)
    assert pr.threshold_for(0.99) == 0.8
    assert pr.threshold_for(0.7) == 0.6


def test_the_recall_at_the_lowest_threshold_is_recall_at_1_and_order_does_not_matter():
    scores, correct = np.array([0.2, 0.9, 0.5]), np.array([False, True, True])
    pr = precision_recall(scores, correct)
    assert pr.recall[-1] == pytest.approx(correct.mean())
    shuffled = precision_recall(scores[[2, 0, 1]], correct[[2, 0, 1]])
    assert np.array_equal(pr.precision, shuffled.precision) and np.array_equal(pr.recall, shuffled.recall)


def test_tied_scores_are_accepted_together_and_nan_never():
    pr = precision_recall(np.array([0.5, 0.5, np.nan, 0.1]), np.array([True, False, True, True]))
    assert pr.thresholds.tolist() == [0.5, 0.1]
    assert pr.precision.tolist() == [0.5, 2 / 3]
    assert pr.recall.tolist() == [0.25, 0.5]  # the unscored query counts against recall
    assert pr.recall_at_full_precision == 0.0 and pr.threshold_for(0.99) is None


def test_a_perfect_ranking_has_unit_area_and_no_queries_give_zeros():
    pr = precision_recall(np.array([3.0, 2.0, 1.0]), np.array([True, True, True]))
    assert (
        pr.average_precision == 1.0 and pr.recall_at_full_precision == 1.0 and pr.threshold_for(0.99) == 1.0
    )
    empty = precision_recall(np.array([]), np.array([], bool))
    assert empty.average_precision == 0.0 and empty.recall_at_full_precision == 0.0
    with pytest.raises(ValueError, match="differ in shape"):
        precision_recall(np.array([1.0]), np.array([True, False]))


def test_recall_at_n_rises_with_the_first_correct_rank():
    correct = [np.array([1, 0, 0], bool), np.array([0, 0, 1], bool), np.array([0, 0, 0], bool)]
    assert recall_curve(correct).tolist() == pytest.approx([1 / 3, 1 / 3, 2 / 3])
    assert recall_curve(correct, 2).tolist() == pytest.approx([1 / 3, 1 / 3])
    assert [first_correct_rank(c) for c in correct] == [1, 3, None]
    assert recall_curve([]).tolist() == []


def test_storage_counts_the_places_of_the_view_only():
    """Keypoint counts read after the view may hold places another writer committed meanwhile: no query
    of the evaluation could retrieve them, so they are not in its storage share."""
    from vprdb.evaluate.table import storage_of
    from vprdb.utility import UtilityState, UtilityView

    k, n = 4, 3
    state = UtilityState(np.ones((n, k)), np.full(n, 2), np.ones(k))
    view = UtilityView.build(
        np.array([10, 11, 12]), np.zeros(n, int), np.arange(n), np.zeros((n, 2)), np.ones((n, k), bool), state
    )
    kept = np.array([[1, 1, 0, 0]] * n, bool)  # half the clusters of every place
    counts = np.full((n, k), 5)
    assert storage_of(kept, view, np.array([10, 11, 12]), counts) == 0.5
    later = np.vstack([counts, [[100, 0, 0, 0]]])  # place 13, committed after the view was read
    assert storage_of(kept, view, np.array([10, 11, 12, 13]), later) == 0.5
