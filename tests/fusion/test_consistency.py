"""Hand-computed cases for the reprojection errors and the three consistency checks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fusion.consistency import FilterConfig, check_consistency, filter_depth
from fusion.reprojection import reproject, stack_depth_maps

F_PX, WIDTH, HEIGHT, PLANE_Z, BASELINE = 100.0, 40, 30, 20.0, 1.0
DISPARITY_PX = F_PX * BASELINE / PLANE_Z          # 5 px between neighbouring cameras
K = np.array([[F_PX, 0, (WIDTH - 1) / 2], [0, F_PX, (HEIGHT - 1) / 2], [0, 0, 1.0]])


def translated(x_m: float) -> np.ndarray:
    """cam_from_world of a camera at (x_m, 0, 0) with the world's axes."""
    out = np.eye(4)
    out[0, 3] = -x_m
    return out


def rig(src_rel_errors, dtype=torch.float64):
    """A camera at the origin looking at the plane z = 20 and sources at x = +-1, +-2 ... m
    whose depth maps are the plane's depth times (1 + error)."""
    offsets = [BASELINE * (1 + i // 2) * (-1) ** i for i in range(len(src_rel_errors))]
    ref = torch.full((HEIGHT, WIDTH), PLANE_Z, dtype=dtype)
    src = torch.stack([ref * (1 + e) for e in src_rel_errors])
    src_T = np.stack([translated(x) for x in offsets])
    return ref, src, np.stack([K] * len(offsets)), src_T, offsets


def expected_c(e: float, shift_px: float, lam: float = 200.0) -> float:
    """c_ij for a source whose depth is off by factor (1 + e), ``shift_px`` disparity away.

    The point at depth Z appears shifted by f b / Z in the source; lifted at Z (1 + e) and
    projected back it lands f b / (Z (1 + e)) back, so xi_p = f b / Z * e / (1 + e), xi_d = e.
    """
    return math.exp(-(abs(shift_px) * e / (1 + e) + lam * e))


def interior(offsets) -> tuple[slice, slice]:
    """Reference pixels whose projections fall inside every source."""
    reach = int(math.ceil(max(abs(o) for o in offsets) * DISPARITY_PX / BASELINE)) + 1
    return slice(None), slice(reach, WIDTH - reach)


@pytest.mark.parametrize("errors, kept", [((0.0005, 0.0005), True), ((0.0006, 0.0006), False),
                                          ((0.0002, 0.0), True)])
def test_dynamic_two_views_give_the_hand_computed_c_geo(errors, kept):
    ref, src, src_K, src_T, offsets = rig(errors)
    result = filter_depth(ref, None, K, np.eye(4), src, src_K, src_T, FilterConfig())
    c = [expected_c(e, DISPARITY_PX * o / BASELINE) for e, o in zip(errors, offsets)]
    rows, cols = interior(offsets)
    assert torch.allclose(result.c_geo[rows, cols], torch.tensor(sum(c), dtype=torch.float64),
                          rtol=0, atol=1e-9)
    assert bool(result.mask[rows, cols].all()) is kept
    assert bool(result.mask[rows, cols].any()) is kept
    if kept:  # both neighbours pass the e^-1 floor: mean of Z, Z (1 + e1), Z (1 + e2)
        fused = PLANE_Z * (3 + sum(errors)) / 3
        assert torch.allclose(result.fused_depth[rows, cols],
                              torch.tensor(fused, dtype=torch.float64), rtol=1e-12)
        assert bool((result.num_consistent[rows, cols] == 2).all())


def test_reprojection_errors_match_the_rig_geometry():
    ref, src, src_K, src_T, offsets = rig((0.003,))
    rep = reproject(ref, K, np.eye(4), src, src_K, src_T)
    rows, cols = interior(offsets)
    xi_p = DISPARITY_PX * 0.003 / 1.003
    assert torch.allclose(rep.reproj_error_px[0][rows, cols],
                          torch.tensor(xi_p, dtype=torch.float64), atol=1e-9)
    assert torch.allclose(rep.rel_depth_error[0][rows, cols],
                          torch.tensor(0.003, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rep.reprojected_depth[0][rows, cols],
                          torch.tensor(PLANE_Z * 1.003, dtype=torch.float64), rtol=1e-12)
    # The source at x = +1 m sees the reference's first 5 columns outside its image.
    assert not bool(rep.valid[0, :, :5].any())
    assert bool(rep.valid[0, :, 6:].all())


def test_neighbour_without_depth_gives_no_reprojection():
    ref, src, src_K, src_T, _ = rig((0.0, 0.0))
    src[0, :, 10:20] = 0.0             # a hole in the first source: columns 10..19
    src[1, :, 10:20] = float("nan")    # and a NaN band in the second
    rep = reproject(ref, K, np.eye(4), src, src_K, src_T)
    # Ref column x lands on column x - 5 of source 0 and x + 5 of source 1.
    assert not bool(rep.valid[0, :, 15:25].any())
    assert bool(rep.valid[0, :, 6:15].all()) and bool(rep.valid[0, :, 25:].all())
    assert not bool(rep.valid[1, :, 5:15].any())
    assert bool(torch.isinf(rep.rel_depth_error[0, :, 15:25]).all())


def test_probability_threshold_drops_confident_geometry():
    ref, src, src_K, src_T, offsets = rig((0.0, 0.0))
    prob = torch.full_like(ref, 0.9)
    prob[:, : WIDTH // 2] = 0.39
    result = filter_depth(ref, prob, K, np.eye(4), src, src_K, src_T, FilterConfig())
    rows, cols = interior(offsets)
    kept = result.mask[rows, cols]
    column = torch.arange(WIDTH)[cols]
    assert bool(kept[:, column >= WIDTH // 2].all())
    assert not bool(kept[:, column < WIDTH // 2].any())
    assert bool((result.fused_depth[~result.mask] == 0).all())
    # Pixels below phi are not checked at all: no confidence either.
    assert bool((result.c_geo[:, : WIDTH // 2] == 0).all())
    assert bool((result.num_consistent[:, : WIDTH // 2] == 0).all())


def errors(*pairs):
    """(N, 1, 1) pixel and relative depth error tensors from (xi_p, xi_d) pairs per neighbour."""
    xi_p = torch.tensor([p for p, _ in pairs], dtype=torch.float64).reshape(-1, 1, 1)
    xi_d = torch.tensor([d for _, d in pairs], dtype=torch.float64).reshape(-1, 1, 1)
    return xi_p, xi_d


INF = (math.inf, math.inf)
STEP = 1 / 1300


@pytest.mark.parametrize("pairs, kept, consistent", [
    ([(0.4, 1.5 * STEP), (0.4, 1.5 * STEP), INF], True, 2),       # 2 views at level 2
    ([(0.6, 1.5 * STEP), (0.6, 1.5 * STEP), INF], False, 2),      # 2 views only at level 3
    ([(0.6, 2.5 * STEP), (0.7, 1.0 * STEP), (0.74, 2.9 * STEP)], True, 3),   # 3 at level 3
    ([(0.1, 2.5 * STEP), (0.1, 2.5 * STEP), INF], False, 2),      # depth error too big for 2
    ([(2.6, 0.0), (0.1, 0.0), (0.1, 9.5 * STEP)], False, 2),      # 1 px error beyond level 10
])
def test_levels_needs_i_views_at_level_i(pairs, kept, consistent):
    result = check_consistency(*errors(*pairs), FilterConfig(check="levels"))
    assert bool(result.passes) is kept
    assert int(result.consistent.sum()) == consistent


def test_levels_with_ten_views_at_level_ten():
    config = FilterConfig(check="levels")
    loose = (2.4, 9.9 * STEP)
    assert bool(check_consistency(*errors(*[loose] * 10), config).passes)
    assert not bool(check_consistency(*errors(*([loose] * 9 + [INF])), config).passes)


@pytest.mark.parametrize("pairs, kept", [
    ([(0.99, 0.0099)] * 3, True),
    ([(0.99, 0.0099)] * 2 + [(1.01, 0.0)], False),
    ([(0.99, 0.0099)] * 2 + [(0.5, 0.0101)], False),
    ([(0.1, 0.001)] * 2 + [INF, INF], False),                     # excellent but only 2 views
    ([(0.1, 0.001)] * 3 + [INF], True),
])
def test_fixed_needs_three_views(pairs, kept):
    assert bool(check_consistency(*errors(*pairs), FilterConfig(check="fixed")).passes) is kept


def test_dynamic_sums_weak_views_and_counts_only_strong_ones():
    # Five neighbours each at combined error 1.2 (c = 0.301): C_geo = 1.506 < 1.8, dropped;
    # seven of them: 2.108, kept, although none reaches the e^-1 floor of "consistent".
    weak = (0.2, 1.0 / 200)
    config = FilterConfig()
    five = check_consistency(*errors(*[weak] * 5), config)
    seven = check_consistency(*errors(*[weak] * 7), config)
    assert float(five.c_geo) == pytest.approx(5 * math.exp(-1.2), abs=1e-12)
    assert not bool(five.passes) and bool(seven.passes)
    assert int(seven.consistent.sum()) == 0
    strong = check_consistency(*errors((0.05, 0.0), (0.0, 0.0004), INF), config)
    assert float(strong.c_geo) == pytest.approx(math.exp(-0.05) + math.exp(-0.08), abs=1e-12)
    assert bool(strong.passes) and int(strong.consistent.sum()) == 2


def test_neighbours_of_different_sizes_match_separate_reprojections():
    ref, src, src_K, src_T, _ = rig((0.001, -0.002))
    small = src[1, :20, :33].clone()
    stacked = stack_depth_maps([src[0], small])
    assert stacked.shape == (2, HEIGHT, WIDTH)
    both = reproject(ref, K, np.eye(4), stacked, src_K, src_T)
    for j, depth in enumerate([src[0], small]):
        alone = reproject(ref, K, np.eye(4), depth[None], src_K[j:j + 1], src_T[j:j + 1])
        assert torch.equal(both.valid[j], alone.valid[0])
        assert torch.equal(both.reproj_error_px[j], alone.reproj_error_px[0])
    assert not bool(both.valid[1, 20:].any())   # rows beyond the small map's height


def test_float32_follows_float64():
    ref, src, src_K, src_T, _ = rig((0.0004, 0.001), dtype=torch.float32)
    r32 = filter_depth(ref, None, K, np.eye(4), src, src_K, src_T)
    r64 = filter_depth(ref.double(), None, K, np.eye(4), src.double(), src_K, src_T)
    assert r32.c_geo.dtype == torch.float32 and r32.fused_depth.dtype == torch.float32
    assert torch.equal(r32.mask, r64.mask)
    assert torch.allclose(r32.c_geo.double(), r64.c_geo, atol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    ref, src, src_K, src_T, _ = rig((0.0004, 0.001), dtype=torch.float32)
    cpu = filter_depth(ref, None, K, np.eye(4), src, src_K, src_T)
    gpu = filter_depth(ref.cuda(), None, K, np.eye(4), src.cuda(), src_K, src_T)
    assert gpu.mask.is_cuda
    assert torch.equal(gpu.mask.cpu(), cpu.mask)
    assert torch.allclose(gpu.c_geo.cpu(), cpu.c_geo, atol=1e-5)


def test_in_frame_scaling_asks_each_framing_neighbour_for_tau_over_n():
    # Ten neighbours; per pixel (column) how many hold it in their image (m) and what they
    # give. Threshold tau * max(m, 1) / 10 = 0.18 * max(m, 1); the paper's rule needs 1.8.
    e = math.exp
    cases = [  # (xi_p of the valid neighbours, m, kept with scaling)
        ([0.5, 0.5], 2, True),             # C = 2 e^-0.5 = 1.213 >= 0.36
        ([1.5] * 5, 5, True),              # C = 5 e^-1.5 = 1.116 >= 0.9
        ([2.0] * 5, 5, False),             # C = 5 e^-2 = 0.677 < 0.9
        ([], 0, False),                    # nothing in frame: C = 0 < 0.18
        ([0.5, 0.5], 10, False),           # 8 of 10 occluded or wrong: 1.213 < 1.8
        ([1.5], 1, True),                  # one neighbour: e^-1.5 = 0.223 >= 0.18
        ([1.8], 1, False),                 # e^-1.8 = 0.165 < 0.18
    ]
    xi_p = torch.full((10, 1, len(cases)), math.inf, dtype=torch.float64)
    in_frame = torch.zeros((10, 1, len(cases)), dtype=torch.bool)
    for col, (errors, m, _) in enumerate(cases):
        xi_p[:len(errors), 0, col] = torch.tensor(errors, dtype=torch.float64)
        in_frame[:m, 0, col] = True
    xi_d = torch.where(torch.isinf(xi_p), math.inf, 0.0)
    scaled = check_consistency(xi_p, xi_d, FilterConfig(dynamic_tau_scaling="in_frame"),
                               in_frame=in_frame)
    paper = check_consistency(xi_p, xi_d, FilterConfig())
    expected_c = [sum(e(-x) for x in errors) for errors, _, _ in cases]
    assert torch.allclose(scaled.c_geo[0], torch.tensor(expected_c, dtype=torch.float64),
                          atol=1e-12)
    assert scaled.passes[0].tolist() == [kept for _, _, kept in cases]
    assert not bool(paper.passes.any())
    with pytest.raises(ValueError, match="in_frame"):
        check_consistency(xi_p, xi_d, FilterConfig(dynamic_tau_scaling="in_frame"))


@pytest.mark.parametrize("error, kept_at_the_sides", [(0.0, True), (0.0003, True),
                                                      (0.001, False)])
def test_in_frame_scaling_keeps_the_image_sides_seen_by_one_neighbour(error, kept_at_the_sides):
    # Sources at x = +1 m and -1 m: reference columns 0..4 lie outside the first one's image,
    # 35..39 outside the second's. There C_geo = c = exp(-(5 e / (1 + e) + 200 e)) of one
    # neighbour against tau * 1 / 2 = 0.9; in between 2 c against 1.8, as in the paper.
    ref, src, src_K, src_T, offsets = rig((error, error))
    c = expected_c(error, DISPARITY_PX)
    scaled = filter_depth(ref, None, K, np.eye(4), src, src_K, src_T,
                          FilterConfig(dynamic_tau_scaling="in_frame"))
    paper = filter_depth(ref, None, K, np.eye(4), src, src_K, src_T, FilterConfig())
    sides = torch.zeros(WIDTH, dtype=torch.bool)
    sides[:5] = sides[35:] = True
    assert torch.allclose(scaled.c_geo[:, sides], torch.tensor(c, dtype=torch.float64),
                          atol=1e-9)
    assert bool((scaled.mask[:, sides] == kept_at_the_sides).all())
    assert not bool(paper.mask[:, sides].any())
    assert bool((scaled.mask[:, ~sides] == (2 * c >= 1.8)).all())
    assert torch.equal(scaled.mask[:, ~sides], paper.mask[:, ~sides])
    if kept_at_the_sides:   # mean of Z and the one neighbour's Z (1 + e)
        assert torch.allclose(scaled.fused_depth[:, sides],
                              torch.tensor(PLANE_Z * (1 + error / 2), dtype=torch.float64),
                              rtol=1e-12)


def test_config_rejects_unknown_check_and_bad_values():
    with pytest.raises(ValueError, match="check"):
        FilterConfig(check="median")
    with pytest.raises(ValueError, match="dynamic_tau"):
        FilterConfig(dynamic_tau=0)
    with pytest.raises(ValueError, match="dynamic_tau_scaling"):
        FilterConfig(dynamic_tau_scaling="visible")
    with pytest.raises(ValueError, match="sampling"):
        FilterConfig(sampling="cubic")
