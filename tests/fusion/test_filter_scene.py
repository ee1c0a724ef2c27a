"""Filtering and fusion on the exact analytic scene (see conftest.py): completeness on perfect
depth maps, outlier removal and precision of the fused cloud with 10 % outliers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from analytic_scene import BOXES, GSD_M, surface_distance
from fusion.backproject import concat_view_points, view_points
from fusion.consistency import FilterConfig, filter_depth
from fusion.metrics import cloud_metrics


def filter_all(scene, depths: np.ndarray, config: FilterConfig):
    """Filter every view against all the others; returns the FilterResults."""
    results = []
    for v in range(len(depths)):
        src = [j for j in range(len(depths)) if j != v]
        results.append(filter_depth(torch.from_numpy(depths[v]), None, scene.K[v],
                                    scene.cam_from_world[v], torch.from_numpy(depths[src]),
                                    scene.K[src], scene.cam_from_world[src], config))
    return results


def with_outliers(scene, share: float, seed: int = 0):
    """Depth maps with ``share`` of the pixels replaced by random depths in each view's range."""
    rng = np.random.default_rng(seed)
    depths = scene.depth.copy()
    is_outlier = rng.random(depths.shape) < share
    for v in range(len(depths)):
        lo, hi = scene.depth[v].min(), scene.depth[v].max()
        depths[v][is_outlier[v]] = rng.uniform(lo, hi, int(is_outlier[v].sum()))
    return depths, is_outlier


@pytest.mark.parametrize("check", ["dynamic", "levels"])
def test_perfect_depth_keeps_pixels_seen_by_two_views(analytic_scene, check):
    results = filter_all(analytic_scene, analytic_scene.depth, FilterConfig(check=check))
    for v, result in enumerate(results):
        sources = [j for j in range(len(results)) if j != v]
        seen = analytic_scene.num_seeing_views(v, sources) >= 2
        mask = result.mask.numpy()
        assert mask[seen].mean() >= 0.99, f"view {v}"
        fused = result.fused_depth.numpy()[mask]
        rel = np.abs(fused - analytic_scene.depth[v][mask]) / analytic_scene.depth[v][mask]
        assert np.median(rel) < 1e-5 and rel.max() < 5e-3, f"view {v}"


def test_dynamic_keeps_two_view_pixels_that_fixed_drops(analytic_scene):
    dynamic = filter_all(analytic_scene, analytic_scene.depth, FilterConfig(check="dynamic"))
    fixed = filter_all(analytic_scene, analytic_scene.depth, FilterConfig(check="fixed"))
    two_view = {"dynamic": [], "fixed": []}
    for v in range(len(dynamic)):
        sources = [j for j in range(len(dynamic)) if j != v]
        exactly_two = analytic_scene.num_seeing_views(v, sources) == 2
        two_view["dynamic"].append(dynamic[v].mask.numpy()[exactly_two])
        two_view["fixed"].append(fixed[v].mask.numpy()[exactly_two])
    # C_geo ~ 2 >= 1.8 with two exact neighbours (measured 0.93: these pixels crowd the depth
    # edges); fixed needs three (measured 0.16 pass anyway, where its 1 px / 1 % tolerance
    # accepts a third view's neighbouring surface).
    assert np.concatenate(two_view["dynamic"]).mean() >= 0.9
    assert np.concatenate(two_view["fixed"]).mean() <= 0.3


def test_in_frame_scaling_keeps_pixels_that_every_framing_neighbour_sees(analytic_scene):
    scaled = filter_all(analytic_scene, analytic_scene.depth,
                        FilterConfig(dynamic_tau_scaling="in_frame"))
    paper = filter_all(analytic_scene, analytic_scene.depth, FilterConfig())
    all_see, only_one = [], {"scaled": [], "paper": []}
    for v in range(len(scaled)):
        sources = [j for j in range(len(scaled)) if j != v]
        seen = analytic_scene.num_seeing_views(v, sources)
        framed = analytic_scene.num_framing_views(v, sources)
        # C_geo ~ seen >= tau * framed / 4 wherever every neighbour framing the point sees it.
        every = (seen == framed) & (framed >= 1)
        all_see.append(scaled[v].mask.numpy()[every])
        one = every & (framed == 1)
        only_one["scaled"].append(scaled[v].mask.numpy()[one])
        only_one["paper"].append(paper[v].mask.numpy()[one])
    assert np.concatenate(all_see).mean() >= 0.99
    # At the sides of the block: seen by the one neighbour that frames them (measured: 853
    # pixels); the paper's rule needs 1.8 and drops them all.
    assert len(np.concatenate(only_one["paper"])) > 500
    assert np.concatenate(only_one["scaled"]).mean() >= 0.99
    assert not np.concatenate(only_one["paper"]).any()


@pytest.mark.parametrize("scaling", ["none", "in_frame"])
def test_outliers_are_removed_and_the_fused_cloud_is_precise(analytic_scene, scaling):
    depths, is_outlier = with_outliers(analytic_scene, 0.10)
    results = filter_all(analytic_scene, depths, FilterConfig(dynamic_tau_scaling=scaling))
    masks = np.stack([r.mask.numpy() for r in results])
    assert masks[is_outlier].mean() <= 0.05

    parts = [view_points(r, analytic_scene.K[v], analytic_scene.cam_from_world[v],
                         torch.from_numpy(analytic_scene.colors[v]), view_index=v)
             for v, r in enumerate(results)]
    cloud = concat_view_points(parts)
    points = cloud.points.numpy()
    assert len(cloud) == int(masks.sum())
    assert (surface_distance(points) < GSD_M).mean() >= 0.99
    # The same through the Tanks-and-Temples metric against a dense sampling of the surfaces.
    metrics = cloud_metrics(points, dense_ground_truth(points), taus=[GSD_M])
    assert metrics["per_tau"][0]["precision"] >= 0.99


def dense_ground_truth(points: np.ndarray, spacing: float = GSD_M / 4) -> np.ndarray:
    """Ground plane and box surfaces sampled every ``spacing`` m around the points' footprint."""
    lo, hi = points[:, :2].min(axis=0) - 1, points[:, :2].max(axis=0) + 1
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], spacing), np.arange(lo[1], hi[1], spacing))
    samples = [np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)]
    for box_lo, box_hi in BOXES:
        axes = [np.linspace(a, b, int(np.ceil((b - a) / spacing)) + 1)
                for a, b in zip(box_lo, box_hi)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        on_face = np.isclose(grid, box_lo).any(axis=1) | np.isclose(grid, box_hi).any(axis=1)
        samples.append(grid[on_face])
    return np.concatenate(samples)
