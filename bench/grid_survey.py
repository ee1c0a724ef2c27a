"""A cheap synthetic survey of any size, for the scale benches: nadir cameras on a grid over a
textured ground plane, written in the MVSNet layout (images/, cams/, pair.txt).

Convention: world Z up, the ground is Z = 0; each camera looks straight down from
``height_m`` (cam_from_world rotation diag(1, -1, -1), OpenCV axes), so the true depth of every
pixel is ``height_m``. Pixel (x, y) of a camera centred at (cx, cy) sees the ground point
((x - K[0, 2]) h / f + cx, -(y - K[1, 2]) h / f + cy). Images are rendered from an analytic
texture, so the plane sweep finds the plane; neighbours in pair.txt are the nearest cameras.
Generating 10,000 views of 32 x 24 takes seconds (``d2hc synth`` renders a real scene).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from pipeline.io.mvsnet_cam import write_cam_file, write_pair_file

HEIGHT_M = 100.0
SPACING_M = 30.0          # footprint 100 m x 75 m at f = width: ~70% overlap along rows


def _texture(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colour of ground points (u, v) metres: sines of several periods."""
    a = np.sin(u / 1.7) * np.cos(v / 2.3) + 0.5 * np.sin((u + 2 * v) / 0.9)
    b = np.cos(u / 3.1 - v / 1.3) + 0.5 * np.sin(v / 0.7)
    c = np.sin((u - v) / 1.1) * np.cos(u / 4.3)
    rgb = np.stack([a, b, c], axis=-1)
    return np.clip(127.5 + 60.0 * rgb, 0, 255).astype(np.uint8)


def grid_shape(num_views: int) -> tuple[int, int]:
    """(rows, cols) of a near-square grid holding ``num_views`` views (the last row partial)."""
    cols = int(np.ceil(np.sqrt(num_views)))
    return int(np.ceil(num_views / cols)), cols


def camera_centres(num_views: int) -> np.ndarray:
    """(V, 3) world centres of the cameras, row by row."""
    _, cols = grid_shape(num_views)
    r, c = np.divmod(np.arange(num_views), cols)
    return np.stack([c * SPACING_M, r * SPACING_M, np.full(num_views, HEIGHT_M)], axis=1)


def neighbour_pairs(num_views: int, k: int = 10) -> dict[int, list[tuple[int, float]]]:
    """{view: [(neighbour, score)]}: the ``k`` nearest cameras on the grid (score 1 / (1 + d))."""
    _, cols = grid_shape(num_views)
    reach = int(np.ceil(np.sqrt(k))) + 1
    dr, dc = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1),
                         indexing="ij")
    dr, dc = dr.ravel(), dc.ravel()
    keep = (dr != 0) | (dc != 0)
    dr, dc = dr[keep], dc[keep]
    order = np.lexsort((dc, dr, np.hypot(dr, dc)))
    dr, dc = dr[order], dc[order]
    r, c = np.divmod(np.arange(num_views), cols)
    nr, nc = r[:, None] + dr, c[:, None] + dc
    index = nr * cols + nc
    valid = (nr >= 0) & (nc >= 0) & (nc < cols) & (index < num_views)
    score = 1.0 / (1.0 + np.hypot(dr, dc))
    out = {}
    for v in range(num_views):
        ok = np.flatnonzero(valid[v])[:k]
        out[v] = [(int(j), float(s)) for j, s in zip(index[v, ok], score[ok])]
    return out


def write_grid_survey(folder: str | os.PathLike, num_views: int, size: tuple[int, int] = (32, 24),
                      depth_num: int = 8) -> Path:
    """Write the survey of ``num_views`` views of ``size`` (width, height) into ``folder``."""
    folder = Path(folder)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "cams").mkdir(exist_ok=True)
    width, height = size
    f = float(width)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    R = np.diag([1.0, -1.0, -1.0])
    xs, ys = np.meshgrid(np.arange(width), np.arange(height))
    du, dv = (xs - K[0, 2]) * HEIGHT_M / f, -(ys - K[1, 2]) * HEIGHT_M / f
    for v, centre in enumerate(camera_centres(num_views)):
        cam_from_world = np.eye(4)
        cam_from_world[:3, :3] = R
        cam_from_world[:3, 3] = -R @ centre
        rgb = _texture(du + centre[0], dv + centre[1])
        cv2.imwrite(str(folder / "images" / f"{v:08d}.png"), rgb[..., ::-1])
        write_cam_file(folder / "cams" / f"{v:08d}_cam.txt", cam_from_world, K,
                       0.8 * HEIGHT_M, 1.2 * HEIGHT_M, depth_num)
    write_pair_file(folder / "pair.txt", neighbour_pairs(num_views))
    return folder
