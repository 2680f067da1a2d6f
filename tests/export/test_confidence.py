"""export.confidence.choose_threshold: the ok threshold for the precision of ok poses."""
import numpy as np
import pytest

from export.confidence import FLOOR, VALIDATION_SEEDS, choose_threshold
from export.trial import TEST_SEEDS


def test_the_threshold_sits_just_above_every_wrong_pose():
    c = np.array([0.99, 0.97, 0.96, 0.95, 0.93, 0.92, 0.91])
    right = np.array([1, 1, 0, 1, 1, 0, 1], bool)
    tau, reached = choose_threshold(c, right)
    assert reached and tau == pytest.approx(0.97)  # 0.96 is wrong: nothing at or below it may be ok
    assert right[c >= tau].all()


def test_a_looser_precision_admits_wrong_poses_in_proportion():
    c = np.linspace(1.0, 0.91, 20)
    right = np.ones(20, bool)
    right[[5, 15]] = False
    tau, reached = choose_threshold(c, right, precision=0.9)
    above = c >= tau
    assert reached and right[above].mean() >= 0.9 and tau == pytest.approx(c[19])  # 18 of 20 right
    # 0.95: 14 of 15 (0.93) and 18 of 20 (0.90) fall short, so only the 5 poses above the first wrong one
    assert choose_threshold(c, right, precision=0.95)[0] == pytest.approx(c[4])


def test_floor_unreachable_and_empty():
    tau, reached = choose_threshold(np.array([0.5, 0.4]), np.array([True, True]))
    assert reached and tau == FLOOR  # all right, but never below the floor
    assert choose_threshold(np.array([1.0, 0.99]), np.array([False, True])) == (1.0, False)
    assert choose_threshold(np.zeros(0), np.zeros(0, bool)) == (1.0, False)
    with pytest.raises(ValueError, match="same length"):
        choose_threshold(np.ones(3), np.ones(2, bool))


def test_ties_count_together():
    # two poses at 0.98, one of them wrong: 0.98 cannot be the threshold
    tau, reached = choose_threshold(np.array([0.99, 0.98, 0.98]), np.array([True, True, False]))
    assert reached and tau == pytest.approx(0.99)


def test_validation_frames_are_not_the_test_frames():
    assert not set(VALIDATION_SEEDS) & set(TEST_SEEDS) and 0 not in VALIDATION_SEEDS
