"""Depth maps against tie points (``fusion.tiepoints``): exact shares on hand-made maps, the
nearest-pixel rule, and the flat-plane oracle exact on coplanar points."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fusion.tiepoints import (depth_sigmas, error_summary, exact_map_shares, fit_plane,
                              nearest_pixels, pixel_sigma, plane_depths, project_points,
                              relative_errors, triangulation_covariances, view_errors)

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 58.0, 23.25], [0.0, 0.0, 1.0]])
SUMMARY_KEYS = ["num_points", "num_with_depth", "share_with_depth", "within_0.1pct",
                "within_0.25pct", "within_0.5pct", "within_1pct", "over_1pct",
                "median_rel_error"]


def _camera() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0]
    T[:3, 3] = [0.3, -0.2, 1.0]
    return T


def _lift(pixels: np.ndarray, depth: np.ndarray, T: np.ndarray) -> np.ndarray:
    """World points seen at ``pixels`` (N, 2) with ``depth`` (N,) by the camera (K, T)."""
    rays = np.linalg.solve(K, np.concatenate([pixels, np.ones((len(pixels), 1))], 1).T).T
    cam = rays * depth[:, None]
    return (cam - T[:3, 3]) @ T[:3, :3]


def test_project_points_inverts_lifting_and_marks_points_behind():
    T = _camera()
    pixels = np.array([[3.2, 4.7], [60.1, 40.0], [-5.0, 10.0]])
    depth = np.array([2.0, 7.5, 3.0])
    world = _lift(pixels, depth, T)
    behind = 2 * (T[:3, :3].T @ -T[:3, 3]) - world[0]      # mirrored through the centre
    projected, z = project_points(np.vstack([world, behind]), K, T)
    np.testing.assert_allclose(projected[:3], pixels, atol=1e-9)
    np.testing.assert_allclose(z[:3], depth, rtol=1e-12)
    assert z[3] < 0 and np.isnan(projected[3]).all()


def test_nearest_pixel_rounds_to_integer_centres_and_keeps_the_image():
    pixels = np.array([[2.4, 3.6], [-0.4, 0.2], [-0.6, 1.0], [W - 0.6, H - 0.6],
                       [W - 0.4, 1.0], [1.0, H - 0.4], [np.nan, np.nan]])
    cols_rows, inside = nearest_pixels(pixels, H, W)
    assert inside.tolist() == [True, True, False, True, False, False, False]
    assert cols_rows[inside].tolist() == [[2, 4], [0, 0], [W - 1, H - 1]]


def test_shares_on_a_map_true_except_known_pixels():
    """20 tie points at distinct pixels; the map holds their true depth except: 3 off by 2 %,
    2 by 0.3 %, 1 by 0.2 %, 1 without depth; 2 points fall outside the image, 1 is behind."""
    rng = np.random.default_rng(3)
    T = _camera()
    cells = rng.permutation(H * W)[:20]
    cols, rows = cells % W, cells // W
    pixels = np.stack([cols, rows], 1) + rng.uniform(-0.45, 0.45, (20, 2))
    depth = rng.uniform(4.0, 9.0, 20)
    world = _lift(pixels, depth, T)
    factor = np.ones(20)
    factor[[0, 1, 2]] = 1.02
    factor[[3, 4]] = 0.997
    factor[5] = 1.002
    depth_map = np.zeros((H, W))
    depth_map[rows, cols] = depth * factor
    depth_map[rows[6], cols[6]] = 0.0                               # no depth
    outside = _lift(np.array([[-3.0, 5.0], [10.0, H + 2.0]]), np.array([5.0, 6.0]), T)
    behind = 2 * (T[:3, :3].T @ -T[:3, 3]) - world[7]
    points = np.vstack([world, outside, behind])

    result = view_errors(points, K, T, {"depth": depth_map}, oracle_on="depth")
    assert len(result.tie_depth) == 20
    assert sorted(map(tuple, result.pixels)) == sorted(zip(cols, rows))
    errors = result.errors["depth"]
    np.testing.assert_allclose(errors[[0, 1, 2]], 0.02, rtol=1e-9)
    np.testing.assert_allclose(errors[[3, 4]], 0.003, rtol=1e-9)
    assert np.isnan(errors[6])

    s = error_summary(errors)
    assert list(s) == SUMMARY_KEYS
    assert (s["num_points"], s["num_with_depth"]) == (20, 19)
    assert s["share_with_depth"] == 19 / 20
    assert s["within_0.1pct"] == 13 / 19            # 19 minus 3 + 2 + 1
    assert s["within_0.25pct"] == 14 / 19
    assert s["within_0.5pct"] == s["within_1pct"] == 16 / 19
    assert s["over_1pct"] == 3 / 19
    assert s["median_rel_error"] == pytest.approx(0.0, abs=1e-12)


def test_plane_oracle_is_exact_on_coplanar_points():
    T = _camera()
    rng = np.random.default_rng(5)
    normal_world = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    centre = T[:3, :3].T @ (np.array([0.0, 0.0, 6.0]) - T[:3, 3])   # 6 ahead of the camera
    u = np.cross(normal_world, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal_world, u)
    a, b = rng.uniform(-2, 2, (2, 40))
    points = centre + a[:, None] * u + b[:, None] * v
    ones = np.ones((H, W))                                       # "has depth" everywhere
    result = view_errors(points, K, T, {"depth": ones}, oracle_on="depth")
    assert len(result.tie_depth) > 20
    plane = error_summary(result.errors["plane"])
    assert plane["within_0.1pct"] == 1.0 and plane["median_rel_error"] < 1e-12

    normal, offset = fit_plane(points @ T[:3, :3].T + T[:3, 3])
    np.testing.assert_allclose(normal, T[:3, :3] @ normal_world * np.sign(
        (T[:3, :3] @ normal_world)[2]), atol=1e-12)
    pixels, depth = project_points(points, K, T)
    np.testing.assert_allclose(plane_depths(normal, offset, pixels, K), depth, rtol=1e-12)


def test_plane_oracle_scores_where_the_reference_map_has_depth_and_not_off_the_plane():
    """Points on two fronto-parallel planes, the right half 10 % nearer: the plane fitted to
    them misses most by > 1 %; the oracle is not scored where the reference map has no depth."""
    T = np.eye(4)
    cols, rows = np.meshgrid(np.arange(4, W, 8), np.arange(4, H, 8))
    pixels = np.stack([cols.ravel(), rows.ravel()], 1).astype(float)
    depth = np.where(pixels[:, 0] < W / 2, 5.0, 4.5)
    points = _lift(pixels, depth, T)
    reference = np.ones((H, W))
    reference[:, :8] = 0.0
    result = view_errors(points, K, T, {"depth": reference}, oracle_on="depth")
    plane = result.errors["plane"]
    assert np.isnan(plane[result.pixels[:, 0] < 8]).all()
    scored = plane[~np.isnan(plane)]
    assert len(scored) == (result.pixels[:, 0] >= 8).sum()
    summary = error_summary(plane)
    assert summary["within_1pct"] < 0.5 and summary["median_rel_error"] > 0.01


def test_oracle_without_a_plane_and_empty_summaries():
    T = np.eye(4)
    two = _lift(np.array([[10.0, 10.0], [20.0, 30.0]]), np.array([3.0, 4.0]), T)
    result = view_errors(two, K, T, {"depth": np.ones((H, W))}, oracle_on="depth")
    assert np.isnan(result.errors["plane"]).all()
    line = np.array([[0.0, 0.0, 2.0], [1.0, 1.0, 3.0], [2.0, 2.0, 4.0]])
    assert fit_plane(line) is None
    empty = error_summary(np.zeros(0))
    assert list(empty) == SUMMARY_KEYS and empty["num_points"] == 0
    assert all(np.isnan(empty[k]) for k in SUMMARY_KEYS[2:])
    inf = error_summary(np.array([np.inf, 0.0, np.nan]))
    assert (inf["num_with_depth"], inf["over_1pct"], inf["within_0.1pct"]) == (2, 0.5, 0.5)


def test_relative_errors_and_inputs_checked():
    np.testing.assert_allclose(relative_errors(np.array([1.1, 0.0, np.nan, -1.0, np.inf]),
                                               np.full(5, 2.0)),
                               [0.45, np.nan, np.nan, np.nan, np.nan], rtol=1e-12)
    with pytest.raises(ValueError, match="one length"):
        relative_errors(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="oracle_on"):
        view_errors(np.zeros((1, 3)), K, np.eye(4), {"depth": np.ones((H, W))}, "filtered")
    with pytest.raises(ValueError, match="one shape"):
        view_errors(np.zeros((1, 3)), K, np.eye(4),
                    {"depth": np.ones((H, W)), "filtered": np.ones((H, W + 1))}, "depth")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        project_points(np.zeros((4, 2)), K, np.eye(4))


# --- the tie points' own error: triangulation covariance, image noise, exact-map shares ---

def _looking_at(center: np.ndarray, target: np.ndarray) -> np.ndarray:
    """cam_from_world (4, 4) of a camera at ``center`` whose z axis points at ``target``."""
    z = (target - center) / np.linalg.norm(target - center)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ center
    return T


def _triangulate(observed: np.ndarray, Ks, Ts, start: np.ndarray, iterations: int = 6):
    """Least-squares points (N, 3) from ``observed`` (N, C, 2) pixels in C cameras (Gauss-Newton
    from ``start`` (N, 3)), as an SfM model's bundle adjustment leaves its points."""
    X = start.copy()
    for _ in range(iterations):
        JtJ, Jtr = np.zeros((len(X), 3, 3)), np.zeros((len(X), 3))
        for c, (k, t) in enumerate(zip(Ks, Ts)):
            cam = X @ t[:3, :3].T + t[:3, 3]
            x, y, z = cam.T
            uv = np.stack([k[0, 0] * x / z + k[0, 2], k[1, 1] * y / z + k[1, 2]], 1)
            d = np.zeros((len(X), 2, 3))
            d[:, 0, 0], d[:, 0, 2] = k[0, 0] / z, -k[0, 0] * x / z**2
            d[:, 1, 1], d[:, 1, 2] = k[1, 1] / z, -k[1, 1] * y / z**2
            J = d @ t[:3, :3]
            JtJ += np.einsum("nki,nkj->nij", J, J)
            Jtr += np.einsum("nki,nk->ni", J, observed[:, c] - uv)
        X = X + np.linalg.solve(JtJ, Jtr[..., None])[..., 0]
    return X


def _rig(baseline: float):
    """Three cameras 100 m above a point at the origin, ``baseline`` apart on a line."""
    target = np.zeros(3)
    Ts = [_looking_at(np.array([b, 0.0, -100.0]), target) for b in (-baseline, 0.0, baseline)]
    return target, [K] * 3, Ts


def test_triangulation_covariance_predicts_the_depth_scatter_of_noisy_triangulations():
    sigma_px, trials = 0.5, 4000
    rng = np.random.default_rng(3)
    predicted = {}
    for baseline in (5.0, 30.0):
        target, Ks, Ts = _rig(baseline)
        clean = np.stack([project_points(target[None], k, t)[0][0] for k, t in zip(Ks, Ts)])
        observed = clean + rng.normal(0, sigma_px, (trials, 3, 2))
        X = _triangulate(observed, Ks, Ts, np.repeat(target[None], trials, 0))
        depth_scatter = np.std(X @ Ts[1][2, :3] + Ts[1][2, 3])
        cov = triangulation_covariances(target[None], [0, 0, 0], [0, 1, 2], np.stack(Ks),
                                        np.stack(Ts), sigma_px)
        predicted[baseline] = depth_sigmas(cov, Ts[1])[0]
        assert predicted[baseline] == pytest.approx(depth_scatter, rel=0.05)
    # depth precision grows with the baseline (about in proportion, for small angles)
    assert predicted[5.0] / predicted[30.0] == pytest.approx(6.0, rel=0.1)


def test_a_point_seen_once_has_no_depth_precision_and_an_exact_map_cannot_match_it():
    target, Ks, Ts = _rig(10.0)
    cov = triangulation_covariances(target[None], [0], [1], np.stack(Ks), np.stack(Ts), 0.5)
    assert np.isinf(depth_sigmas(cov, Ts[1])).all()
    assert exact_map_shares(depth_sigmas(cov, Ts[1]))["within_1pct"] == 0.0


def test_pixel_sigma_recovers_the_image_noise_of_triangulated_points():
    _, Ks, Ts = _rig(20.0)
    rng = np.random.default_rng(5)
    truth = rng.uniform([-8, -8, -5], [8, 8, 5], (600, 3))
    sigma_px = 0.4
    observed = np.stack([project_points(truth, k, t)[0] for k, t in zip(Ks, Ts)], 1)
    observed += rng.normal(0, sigma_px, observed.shape)
    X = _triangulate(observed, Ks, Ts, truth)
    point_idx = np.repeat(np.arange(len(X)), 3)
    image_idx = np.tile(np.arange(3), len(X))
    found = pixel_sigma(X, point_idx, image_idx, observed.reshape(-1, 2), np.stack(Ks),
                        np.stack(Ts))
    # the plain RMS would be sqrt(1/2) of it: 3 of each point's 6 residuals are fitted away
    assert found == pytest.approx(sigma_px, rel=0.05)


def test_exact_map_shares_are_the_shares_gaussian_tie_point_errors_give():
    rng = np.random.default_rng(11)
    sigmas = rng.choice([0.0, 0.0004, 0.001, 0.003], size=200_000)
    errors = np.abs(rng.normal(0.0, 1.0, sigmas.size) * sigmas)
    shares = exact_map_shares(sigmas)
    for t in (0.001, 0.0025, 0.005, 0.01):
        assert shares[f"within_{t * 100:g}pct"] == pytest.approx(np.mean(errors <= t), abs=0.004)
    assert exact_map_shares(np.zeros(3))["within_0.1pct"] == 1.0
    assert np.isnan(exact_map_shares(np.zeros(0))["within_1pct"])
