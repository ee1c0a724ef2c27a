"""The raster products against ground truth: a DSM against a ground-truth cloud rasterised on
its grid, an orthophoto against the synthetic generator's true orthophoto.

The DSM's tags (``pipeline.io.geotiff``, written by ``pipeline.stages.dsm``) hold its product
frame, so a cloud in the scene's file coordinates is mapped onto the raster's grid exactly as
the fused points were.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from pipeline.io.geotiff import GSD_TAG, PERCENTILE_TAG, PRODUCT_FRAME_TAG, read_raster
from tiling import ProductFrame


def _product_frame(path: Path, tags: dict) -> ProductFrame:
    try:
        return ProductFrame.from_dict(json.loads(tags[PRODUCT_FRAME_TAG]))
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"{path}: no readable {PRODUCT_FRAME_TAG} tag (is it a d2hc DSM or "
                         f"orthophoto?): {exc}") from exc


def _gsd(path: Path, tags: dict, gt_path: Path, gsd_m: float | None) -> float:
    """The tolerance of "within 1 GSD": given, else the generator's (synth_meta.json beside
    the ground truth), else the DSM's tag."""
    if gsd_m is not None:
        return float(gsd_m)
    meta = gt_path.parent / "synth_meta.json"
    if meta.is_file():
        return float(json.loads(meta.read_text())["gsd_m"])
    if GSD_TAG in tags:
        return float(tags[GSD_TAG])
    raise ValueError(f"{path}: no ground sample distance known (no synth_meta.json beside "
                     f"{gt_path}, no {GSD_TAG} tag); pass --gsd")


def evaluate_dsm(dsm_path: str | os.PathLike, gt_path: str | os.PathLike,
                 gsd_m: float | None = None) -> dict:
    """RMSE, median absolute error, share of cells within 1 GSD and completeness of the DSM
    at ``dsm_path`` against the cloud ``gt_path`` rasterised on the DSM's grid with the DSM's
    own cell statistic (the percentile in its tags)."""
    from fusion.dsm import cell_heights, dsm_errors
    from pipeline.io.ply import read_ply

    dsm_path, gt_path = Path(dsm_path), Path(gt_path)
    data, grid, _, tags = read_raster(dsm_path)
    frame = _product_frame(dsm_path, tags)
    heights = np.asarray(data, dtype=np.float64)      # nodata reads as NaN
    gt = frame.from_file(read_ply(gt_path).points)
    percentile = float(tags.get(PERCENTILE_TAG, 90.0))
    truth, _ = cell_heights(gt[:, :2], gt[:, 2], grid, percentile)
    gsd = _gsd(dsm_path, tags, gt_path, gsd_m)
    return {"dsm": str(dsm_path), "gt": str(gt_path), "gsd_m": gsd, "cell_m": grid.cell_m,
            "percentile": percentile, **dsm_errors(heights, truth, gsd)}


def evaluate_ortho(ortho_path: str | os.PathLike, synth_dir: str | os.PathLike,
                   dsm_path: str | os.PathLike | None = None) -> dict:
    """Mean absolute colour error and SSIM of the orthophoto at ``ortho_path`` against the true
    orthophoto of the generated scene ``synth_dir``, rendered at the same cell centres (at the
    DSM's heights when ``dsm_path`` is given), over the cells both cover; ``coverage`` is the
    share of the DSM's cells (without a DSM: of the cells in the scene) that are coloured."""
    from fusion.image_metrics import mean_abs_error, ssim
    from pipeline.synth.truth_rasters import truth_rasters_for_scene

    ortho_path = Path(ortho_path)
    data, grid, _, tags = read_raster(ortho_path)
    frame = _product_frame(ortho_path, tags)
    rgba = np.moveaxis(np.asarray(data), 0, -1)
    height, surface = np.zeros((grid.height, grid.width)), None
    if dsm_path is not None:
        dsm = read_raster(dsm_path)[0]
        surface = np.isfinite(dsm)
        height = np.where(surface, dsm, 0.0)
    centres = grid.centres()
    product = np.concatenate([centres, height[..., None]], axis=-1)
    world_xy = frame.to_world(product)[..., :2] + frame.world_offset[:2]
    truth_rgb, _, valid = truth_rasters_for_scene(synth_dir, world_xy)
    coloured = rgba[..., 3] > 0
    mask = valid & coloured
    # coverage: of the cells with a height (of every cell without the DSM), the share coloured
    base = valid if surface is None else surface
    return {"ortho": str(ortho_path), "scene": str(synth_dir), "cells": int(mask.sum()),
            "coverage": float((coloured & base).sum() / max(base.sum(), 1)),
            "mae": mean_abs_error(rgba[..., :3], truth_rgb, mask),
            "ssim": ssim(rgba[..., :3], truth_rgb, mask)}
