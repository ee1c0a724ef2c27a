"""View selection (MVSNet score) and sparse depth ranges against brute-force references."""

import math

import numpy as np
import pytest

from pipeline.scene import view_selection
from pipeline.scene.view_selection import angle_weight, depth_ranges_from_points, select_views


def _random_case(seed=0, num_views=7, num_points=40):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-1, 1, (num_points, 3))
    centers = rng.uniform(-1, 1, (num_views, 3)) + [0, 0, 6]
    seen = rng.random((num_points, num_views)) < 0.35
    seen[:, -1] = False  # the last view shares nothing
    seen[0, -1] = True   # ... except one point seen by it alone
    seen[0, :-1] = False
    point_idx, view_idx = np.nonzero(seen)
    return points, point_idx, view_idx, centers


def _brute_force_scores(points, point_idx, view_idx, centers):
    num_views = len(centers)
    score = np.zeros((num_views, num_views))
    seen = {(p, v) for p, v in zip(point_idx.tolist(), view_idx.tolist())}
    for i in range(num_views):
        for j in range(num_views):
            if i == j:
                continue
            for p in range(len(points)):
                if (p, i) in seen and (p, j) in seen:
                    a, b = centers[i] - points[p], centers[j] - points[p]
                    cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
                    theta = math.degrees(math.acos(min(1.0, max(-1.0, cos))))
                    sigma = 1.0 if theta <= 5 else 10.0
                    score[i, j] += math.exp(-(theta - 5) ** 2 / (2 * sigma ** 2))
    return score


def _expected_neighbors(score, k):
    out = []
    for i in range(len(score)):
        cands = sorted(((-score[i, j], j) for j in range(len(score)) if score[i, j] > 0))
        out.append([(j, -s) for s, j in cands[:k]])
    return out


def _assert_same(got, expected):
    assert len(got) == len(expected)
    for g, e in zip(got, expected):
        assert [j for j, _ in g] == [j for j, _ in e]
        np.testing.assert_allclose([s for _, s in g], [s for _, s in e], rtol=1e-12)


@pytest.mark.parametrize("k", [2, 10])
def test_select_views_matches_brute_force(k):
    points, point_idx, view_idx, centers = _random_case()
    got = select_views(points, point_idx, view_idx, centers, num_neighbors=k)
    expected = _expected_neighbors(_brute_force_scores(points, point_idx, view_idx, centers), k)
    _assert_same(got, expected)
    assert got[-1] == []  # a view sharing no point has no neighbours
    assert all(len(n) <= k for n in got)


def test_sparse_accumulation_and_small_batches_agree(monkeypatch):
    points, point_idx, view_idx, centers = _random_case(seed=3)
    expected = select_views(points, point_idx, view_idx, centers)
    monkeypatch.setattr(view_selection, "DENSE_MAX_ENTRIES", 0)
    monkeypatch.setattr(view_selection, "PAIRS_PER_BATCH", 3)
    _assert_same(select_views(points, point_idx, view_idx, centers), expected)


def test_duplicate_observations_count_once():
    points, point_idx, view_idx, centers = _random_case(seed=5)
    doubled = select_views(points, np.r_[point_idx, point_idx], np.r_[view_idx, view_idx], centers)
    _assert_same(doubled, select_views(points, point_idx, view_idx, centers))


def test_score_of_known_angles():
    # One point at the origin; view 0 on the z axis, views 1 and 2 at 5 and 15 degrees from it.
    points = np.zeros((1, 3))
    angles = np.radians([0.0, 5.0, 15.0])
    centers = 10 * np.stack([np.sin(angles), np.zeros(3), np.cos(angles)], axis=1)
    got = select_views(points, [0, 0, 0], [0, 1, 2], centers)
    # 0-1: 5 deg -> 1; 0-2: 15 deg -> exp(-100/200); 1-2: 10 deg -> exp(-25/200)
    assert [j for j, _ in got[0]] == [1, 2]
    np.testing.assert_allclose([s for _, s in got[0]], [1.0, math.exp(-0.5)], rtol=1e-12)
    np.testing.assert_allclose([s for _, s in got[2]], [math.exp(-0.125), math.exp(-0.5)],
                               rtol=1e-12)
    np.testing.assert_allclose(angle_weight(np.array([4.0, 5.0, 15.0])),
                               [math.exp(-0.5), 1.0, math.exp(-0.5)], rtol=1e-15)


def test_select_views_rejects_out_of_range_observations():
    with pytest.raises(ValueError, match="view_idx"):
        select_views(np.zeros((2, 3)), [0, 1], [0, 5], np.zeros((3, 3)))


def _brute_force_ranges(points, point_idx, view_idx, cams, q, margin):
    out = np.full((len(cams), 2), np.nan)
    for v in range(len(cams)):
        pts = points[point_idx[view_idx == v]]
        z = (pts @ cams[v, :3, :3].T + cams[v, :3, 3])[:, 2]
        z = z[z > 0]
        if z.size:
            out[v] = np.percentile(z, q) * [1 - margin, 1 + margin]
    return out


@pytest.mark.parametrize("margin", [0.0, 0.25])
def test_depth_ranges_match_numpy_percentiles(margin):
    rng = np.random.default_rng(1)
    points = rng.uniform(-2, 2, (300, 3))
    cams = np.tile(np.eye(4), (4, 1, 1))
    cams[:, 2, 3] = [5.0, 3.0, 1.0, 8.0]  # view 2: some points behind the camera
    seen = rng.random((300, 4)) < 0.5
    seen[:, 3] = False                    # view 3 sees nothing
    point_idx, view_idx = np.nonzero(seen)
    got = depth_ranges_from_points(points, point_idx, view_idx, cams, (1, 99), margin)
    expected = _brute_force_ranges(points, point_idx, view_idx, cams, [1, 99], margin)
    np.testing.assert_allclose(got[:3], expected[:3], rtol=1e-12)
    assert np.isnan(got[3]).all()
    assert got[2, 0] > 0
