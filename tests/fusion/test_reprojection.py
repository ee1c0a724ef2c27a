"""The closed-form reprojection against an explicit lift-project-lift-project chain, the two
samplers on hand-computed ramps, and results that do not depend on how the work is blocked."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import fusion.reprojection as reprojection
from fusion.consistency import FilterConfig, filter_depth
from fusion.reprojection import reproject

F_PX, WIDTH, HEIGHT = 100.0, 40, 30
K = np.array([[F_PX, 0, (WIDTH - 1) / 2], [0, F_PX, (HEIGHT - 1) / 2], [0, 0, 1.0]])


def rotation(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.radians(degrees)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * cross + (1 - np.cos(a)) * cross @ cross


def camera(R: np.ndarray, centre) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = -R @ np.asarray(centre, float)
    return out


def explicit_chain(ref_depth: np.ndarray, T_ref, T_src, src_plane_depth: float):
    """xi_p, xi_d, d' of every reference pixel through a neighbour whose depth map is the
    constant ``src_plane_depth`` (so any sampler reads exactly that), step by step in float64."""
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    world = np.linalg.inv(T_ref) @ np.vstack([np.linalg.inv(K) @ pix * ref_depth.ravel(),
                                              np.ones(xs.size)])
    q_cam = (T_src @ world)[:3]
    q = (K @ q_cam)[:2] / q_cam[2]                                      # neighbour pixel
    lifted = np.linalg.inv(K) @ np.vstack([q, np.ones(xs.size)]) * src_plane_depth
    back = T_ref @ np.linalg.inv(T_src) @ np.vstack([lifted, np.ones(xs.size)])
    p = (K @ back[:3])[:2] / back[2]
    xi_p = np.hypot(p[0] - xs.ravel(), p[1] - ys.ravel())
    xi_d = np.abs(back[2] - ref_depth.ravel()) / ref_depth.ravel()
    inside = (q[0] >= 0) & (q[0] <= WIDTH - 1) & (q[1] >= 0) & (q[1] <= HEIGHT - 1)
    return [a.reshape(HEIGHT, WIDTH) for a in (xi_p, xi_d, back[2], inside)]


@pytest.mark.parametrize("sampling", ["bilinear", "nearest"])
def test_closed_form_matches_the_explicit_chain_under_rotation(sampling):
    # A tilted reference over a slanted plane, a neighbour rotated about all three axes and
    # moved along the optical axis too (e_z != 0).
    T_ref = camera(rotation([1, 0.3, 0], 8), [0.0, 0.0, 0.0])
    T_src = camera(rotation([0.2, 1, 0.5], 5), [0.8, -0.3, 0.4])
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    ref_depth = 20.0 + 0.02 * xs - 0.03 * ys
    src_plane = 20.3
    xi_p, xi_d, depth, inside = explicit_chain(ref_depth, T_ref, T_src, src_plane)
    src = torch.full((1, HEIGHT, WIDTH), src_plane, dtype=torch.float64)
    # (The neighbour's depth is up to 6 % off the points': a wide surface band lets bilinear
    # sampling read it everywhere.)
    rep = reproject(torch.from_numpy(ref_depth), K, T_ref, src, K[None], T_src[None],
                    surface_rel_depth=0.2, sampling=sampling)
    ok = rep.valid[0].numpy()
    assert ok[inside].all() and 0.3 < inside.mean() < 0.95
    np.testing.assert_allclose(rep.reproj_error_px[0].numpy()[ok], xi_p[ok], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(rep.rel_depth_error[0].numpy()[ok], xi_d[ok], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rep.reprojected_depth[0].numpy()[ok], depth[ok], rtol=1e-12)


def test_samplers_on_a_depth_ramp():
    # Identical cameras 6 cm apart at Z = 20 m: q = x - 0.3 px, q_z = Z. The neighbour's map is
    # a ramp s(u) = Z (1 + a u) along its columns u. Bilinear reads s(x - 0.3), nearest reads
    # s(x) (x - 0.3 rounds to x), so k = s / Z and xi_d = |1 - k| = a (x - 0.3) or a x.
    Z, a = 20.0, 1e-4
    T_src = np.eye(4)
    T_src[0, 3] = -0.06
    ref = torch.full((HEIGHT, WIDTH), Z, dtype=torch.float64)
    u = torch.arange(WIDTH, dtype=torch.float64)
    src = (Z * (1 + a * u)).expand(HEIGHT, WIDTH)[None].contiguous()
    x = np.arange(1, WIDTH)
    for sampling, read_at in (("bilinear", x - 0.3), ("nearest", x)):
        rep = reproject(ref, K, np.eye(4), src, K[None], T_src[None], sampling=sampling)
        k = 1 + a * read_at
        np.testing.assert_allclose(rep.rel_depth_error[0, 5, 1:].numpy(), a * read_at,
                                   rtol=1e-9)
        np.testing.assert_allclose(rep.reprojected_depth[0, 5, 1:].numpy(), Z * k, rtol=1e-12)
        # Back along the baseline: p' is 6 cm * f / d' = 0.3 / k px the other way, xi_p =
        # 0.3 |1 - k| / k.
        np.testing.assert_allclose(rep.reproj_error_px[0, 5, 1:].numpy(),
                                   0.3 * (k - 1) / k, rtol=1e-9)
        # Column 0 reads q = -0.3: off the pixel centres for bilinear, pixel 0 for nearest.
        assert bool(rep.valid[0, :, 0].all()) is (sampling == "nearest")


def test_bilinear_sampling_leaves_out_a_pixel_off_the_surface():
    # An outlier pixel (depth x 1.5) among the four around q: bilinear over the other three,
    # renormalised, reads the plane exactly; the nearest pixel is the outlier itself.
    Z = 20.0
    T_src = np.eye(4)
    T_src[0, 3] = -0.06                                   # q = x - 0.3 px
    ref = torch.full((HEIGHT, WIDTH), Z, dtype=torch.float64)
    src = torch.full((1, HEIGHT, WIDTH), Z, dtype=torch.float64)
    src[0, 10, 20] = 1.5 * Z
    rep = reproject(ref, K, np.eye(4), src, K[None], T_src[None])
    assert float(rep.rel_depth_error[0, 10, 20]) == pytest.approx(0.0, abs=1e-12)  # q = 19.7
    assert float(rep.rel_depth_error[0, 10, 21]) == pytest.approx(0.0, abs=1e-12)  # q = 20.7
    near = reproject(ref, K, np.eye(4), src, K[None], T_src[None], sampling="nearest")
    assert float(near.rel_depth_error[0, 10, 20]) == pytest.approx(0.5, rel=1e-9)  # pixel 20


@pytest.mark.parametrize("check", ["dynamic", "levels", "fixed"])
def test_results_do_not_depend_on_the_blocking(analytic_scene, monkeypatch, check):
    scene = analytic_scene
    rng = np.random.default_rng(1)
    depth = torch.from_numpy(scene.depth * (1 + 0.002 * rng.standard_normal(scene.depth.shape)))
    config = FilterConfig(check=check, dynamic_tau_scaling="in_frame")

    def run():
        return filter_depth(depth[0], None, scene.K[0], scene.cam_from_world[0], depth[1:],
                            scene.K[1:], scene.cam_from_world[1:], config)

    whole = run()                            # one block: 6912 pixels x 4 neighbours
    monkeypatch.setattr(reprojection, "CPU_BLOCK_PAIRS", 1000)   # 7 pixel chunks, 1 neighbour
    pieces = run()
    assert torch.equal(whole.mask, pieces.mask)
    assert torch.equal(whole.num_consistent, pieces.num_consistent)
    for name in ("fused_depth", "c_geo"):       # sums in another order: equal to rounding
        assert torch.allclose(getattr(whole, name), getattr(pieces, name), rtol=1e-12, atol=0)
