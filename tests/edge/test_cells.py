"""edge.cells.within against a KD tree and the definition."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from edge import cells


def _tree(points, queries, radii):
    d, _ = cKDTree(points).query(queries, distance_upper_bound=float(np.max(radii)) * 1.0001)
    return d <= radii


@pytest.mark.parametrize("n, spread", [(1, 0.05), (300, 0.05), (2000, 0.5)])
def test_within_is_the_trees_answer(n, spread):
    rng = np.random.default_rng(n)
    p = rng.normal(size=(n, 3)) * spread + [0.0, 0.0, 0.8]
    q = rng.normal(size=(5000, 3)) * spread * 1.5 + [0.0, 0.0, 0.8]
    r = rng.uniform(0.001, 0.02, size=len(q))
    got = cells.within(p, q, r)
    assert np.array_equal(got, _tree(p, q, r))
    assert 0 < got.sum() < len(q)  # both answers occur


def test_a_point_on_the_radius_counts_and_one_beyond_does_not():
    p = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0]])
    q = np.array([[0.0, 0.0, 1.25], [0.0, 0.0, 1.26], [0.5, 0.0, 0.75], [9.0, 9.0, 9.0]])
    assert cells.within(p, q, 0.25).tolist() == [True, False, True, False]


def test_a_flat_wide_cloud_keeps_the_grid_small():
    # 1 km x 1 km in x and y, no extent in z, 1 mm radii: the side grows, the answer does not change
    rng = np.random.default_rng(3)
    p = np.c_[rng.uniform(0, 1000, size=(4000, 2)), np.zeros(4000)]
    q = p[:200] + rng.normal(size=(200, 3)) * 0.001
    r = np.full(200, 0.001)
    assert np.array_equal(cells.within(p, q, r), _tree(p, q, r))


def test_empty_inputs_and_bad_radii():
    assert cells.within(np.zeros((0, 3)), np.ones((3, 3)), 1.0).tolist() == [False] * 3
    assert cells.within(np.ones((3, 3)), np.zeros((0, 3)), 1.0).shape == (0,)
    assert cells.within(np.zeros((1, 3)), np.array([[np.nan, 0.0, 0.0]]), 1.0).tolist() == [False]
    with pytest.raises(ValueError, match="radii"):
        cells.within(np.zeros((1, 3)), np.zeros((1, 3)), -1.0)
    with pytest.raises(ValueError, match="radii"):
        cells.within(np.zeros((1, 3)), np.zeros((1, 3)), np.inf)


def test_fraction_within_posed_is_the_trees_answer_in_each_pose():
    from edge.register import rotations

    rng = np.random.default_rng(3)
    model = rng.normal(size=(800, 3)) * 0.04
    R = rotations(6)
    t = rng.normal(size=(6, 3)) * 0.01 + [0.0, 0.0, 0.7]
    # camera-frame points: the model seen in pose 0, half of them jittered off it
    q = model[:400] @ R[0].T + t[0] + rng.normal(size=(400, 3)) * np.r_[np.zeros(200), np.full(200, 0.01)][:, None]
    r = rng.uniform(0.002, 0.01, size=len(q))
    got = cells.fraction_within_posed(model, q, r, R, t)
    want = [np.mean(_tree(model, (q - t[h]) @ R[h], r)) for h in range(len(R))]
    np.testing.assert_array_equal(got, want)
    assert got[0] > 0.5 > got[1:].max()  # the pose the points came from, and the others
    assert cells.fraction_within_posed(model[:0], q, r, R, t).tolist() == [0.0] * 6
