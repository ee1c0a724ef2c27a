"""Orthophoto colours of DSM cells from calibrated views with filtered depth maps.

Given the 3D point of every DSM cell (its centre at its height) and a set of views (image and
filtered depth map), each cell takes the colour of the views that see it, blended so that the
most nadir, highest-resolution view dominates while colour changes smoothly where views start
or stop seeing the surface.

Convention:
    ``cam_from_world`` (4, 4) world-to-camera with OpenCV axes (x right, y down, z forward);
    ``K`` (3, 3) with integer pixel centres: the world point p lands at pixel
    ``(u, v) = (K (R p + t))[:2] / z`` with ``z = (R p + t)[2]``, its depth; pixel (x, y) covers
    ``[x - 0.5, x + 0.5] x [y - 0.5, y + 0.5]``. A depth map value 0 (or non-finite) means "no
    depth". ``up`` (3,) is the world's up direction (the ground frame's z axis). World points
    are float64 (UTM coordinates lose centimetres in float32).

Visibility and sampling (per cell and view):
    The cell's point must be in front of the camera (z > 0) and project within the pixel
    centres, ``u in [0, W - 1]``, ``v in [0, H - 1]``, so that the four bilinear taps exist.
    Of the four taps, those whose depth d agrees with the point's, ``|d - z| <= depth_tolerance
    * z``, are *on the surface*; the view sees the cell when the taps on the surface carry at
    least ``min_surface_weight`` of the bilinear weight (0.25 is a little looser than "the
    nearest pixel agrees", which always carries >= 0.25). Colour and feather are bilinear over
    the taps on the surface only, renormalised, so colours never bleed across a depth edge
    (a roof's colour onto the ground beside it) and a pixel the filter removed never
    contributes.

Weighting and blending:
    A view that sees a cell gets the log-weight

        s * (a * log cos(theta) + b * log(f / z) + log(feather)),

    theta the angle between the ray from the point to the camera centre and ``up`` (cos clamped
    to >= 1e-6), f the mean focal length in pixels (f / z: pixels per metre at the point, the
    resolution), ``a = nadir_power``, ``b = resolution_power``, ``s = sharpness``. ``feather``
    ramps linearly from 0 outside the image and outside the depth map's valid region to 1 at
    ``feather_px`` pixels inside: ``clip(dist / feather_px, 0, 1)`` with ``dist`` the
    Euclidean distance transform (``cv2.distanceTransform``) of the valid mask padded by one
    invalid pixel all round, so a valid pixel on the image border has dist 1. The colour is the
    weighted mean over the views that see the cell (weights normalised per cell: a softmax of
    the log-weights, accumulated over views as a running maximum and rescaled sums, so no
    exp() under- or overflows). ``a`` and ``b`` trade obliquity against resolution; ``s`` sets
    how strongly the best view dominates: the weight ratio of two views is their score ratio to
    the power s. As every weight goes continuously to 0 at its view's image and mask borders,
    the blend has no seams there; ``best_view`` is the view of highest weight.

Exposure (``exposure_correction``):
    Views of one survey differ in gain and white balance, which blending turns into visible
    patches. A per-view, per-channel gain g_j is estimated under the model ``colour_j = g_j *
    colour`` (the sensor's gain acts on linear light; through a pure gamma it stays a gain in
    8-bit values) from a subsample of the cells: every k-th cell, at most
    ``exposure_sample_cells``, each view sampled once. In log space, every observation's
    deviation from the mean log colour of its cell (unweighted over the views that see the
    cell, colours corrected by the current gains) is taken, and each view's median deviation
    over cells seen by >= 2 views is added to its log gain; the updates are centred so that the
    gains keep a geometric mean of 1 over the estimated views (the orthophoto keeps the
    survey's mean exposure). Rounds repeat until no log gain moves by ``EXPOSURE_TOL``, at most
    ``exposure_iterations`` (each round removes about half of what is left: three views with
    one 30 % brighter need about 6 rounds for 0.1 %). The unweighted mean, not the blend, is
    the reference, as a dominant view would otherwise be compared mostly with itself and stay
    uncorrected. Channel values outside [EXPOSURE_MIN_DN, EXPOSURE_MAX_DN] (dark: noisy
    ratios; saturated: clipped) are left out; a view with fewer than EXPOSURE_MIN_SAMPLES
    usable observations in a channel keeps gain 1 there. Colours are divided by their view's
    gain before blending. The estimate depends on the cells it is given: a tiled pipeline
    should estimate the gains once for the scene (``estimate_view_gains`` on a subsample of all
    cells) and pass them to every tile (``view_gain``), or neighbouring tiles may differ
    slightly in tone.

Defaults, as measured on two synthetic surveys (``pipeline.synth``, 16 views of 256 x 192 px,
exposure jitter 8 %, white balance jitter 3 %, exact DSM and depth maps, JPEG images; MAE
against ``truth_rasters`` at one GSD per cell, these defaults otherwise): exposure correction
lowers the MAE from 2.66 to 2.16 and from 3.74 to 3.67 DN (SSIM unchanged to 0.001).
Sharpness 1 to 8 and nadir power 0 to 8 change the MAE by less than 0.05 DN (exact depth lets
any view give the right colour; with real depth errors the best view should dominate, hence
s = 4). A feather of 0 / 16 / 32 / 64 px gives 2.15 / 2.16 / 2.18 / 2.27 DN on the first
survey, while without feathering an exposure difference left between views shows as a step
at image borders (``tests/fusion/test_ortho.py``), hence 16 px.

Cells are processed in chunks of ``chunk_cells`` per view, views in the outer loop, so each
view's feather map is computed once per pass (two passes with the gain estimate); besides the
output, the per-cell accumulators take about 46 bytes per cell.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

EXPOSURE_MIN_DN, EXPOSURE_MAX_DN = 10.0, 245.0
EXPOSURE_MIN_SAMPLES = 32
EXPOSURE_TOL = 1e-4
MIN_COS = 1e-6


@dataclass(frozen=True)
class OrthoConfig:
    """How views are tested, weighted and blended into orthophoto colours (module doc)."""

    depth_tolerance: float = 0.01
    """Relative depth agreement, |d - z| <= tol * z, for a depth-map tap to be on the surface."""
    min_surface_weight: float = 0.25
    """Share of the bilinear weight the on-surface taps must carry for the view to see the cell."""
    feather_px: float = 16.0
    """Pixels over which a view's weight ramps up from its image and depth-mask borders (0: off)."""
    nadir_power: float = 2.0
    """Exponent a of cos(angle from up): larger prefers nadir views more."""
    resolution_power: float = 1.0
    """Exponent b of f / z (pixels per metre): larger prefers closer, finer views more."""
    sharpness: float = 4.0
    """Power s on the whole weight before normalising: larger lets the best view dominate more."""
    exposure_correction: bool = True
    """Estimate and divide out a per-view, per-channel gain (module doc)."""
    exposure_iterations: int = 20
    """Most rounds of the gain estimate (it stops once no log gain moves by EXPOSURE_TOL)."""
    exposure_sample_cells: int = 1 << 18
    """At most this many cells (every k-th) are used to estimate the gains."""
    chunk_cells: int = 1 << 20
    """Cells processed at once per view (bounds the temporaries)."""

    @classmethod
    def _field_prefix(cls) -> str:
        """How errors name a field ("OrthoConfig.", a config section's "ortho.")."""
        return "OrthoConfig."

    def __post_init__(self) -> None:
        def fail(name: str, rule: str) -> None:
            raise ValueError(f"{self._field_prefix()}{name} must be {rule}, got "
                             f"{getattr(self, name)!r}")

        for name in ("depth_tolerance", "sharpness"):
            if not getattr(self, name) > 0:
                fail(name, "> 0")
        for name in ("feather_px", "nadir_power", "resolution_power"):
            if not getattr(self, name) >= 0:
                fail(name, ">= 0")
        if not 0 < self.min_surface_weight <= 1:
            fail("min_surface_weight", "in (0, 1]")
        if not isinstance(self.exposure_correction, bool):
            fail("exposure_correction", "true or false")
        for name, low in (("exposure_iterations", 1), ("exposure_sample_cells", 1),
                          ("chunk_cells", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                fail(name, f"an integer >= {low}")


@dataclass(frozen=True, eq=False)
class OrthoView:
    """One view: ``K`` (3, 3), ``cam_from_world`` (4, 4), ``image`` (H, W, 3) uint8 RGB,
    ``depth`` (H, W) float filtered depth (camera z, 0 where the filter removed the pixel)."""

    K: np.ndarray
    cam_from_world: np.ndarray
    image: np.ndarray
    depth: np.ndarray

    def __post_init__(self) -> None:
        K = np.asarray(self.K, np.float64)
        T = np.asarray(self.cam_from_world, np.float64)
        image, depth = np.asarray(self.image), np.asarray(self.depth)
        if K.shape != (3, 3) or T.shape != (4, 4):
            raise ValueError(f"OrthoView: K must be (3, 3) and cam_from_world (4, 4), "
                             f"got {K.shape} and {T.shape}")
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"OrthoView: image must be (H, W, 3) uint8, "
                             f"got {image.shape} {image.dtype}")
        if depth.shape != image.shape[:2]:
            raise ValueError(f"OrthoView: depth {depth.shape} must match the image's (H, W) "
                             f"{image.shape[:2]}")
        if min(depth.shape) < 2:
            raise ValueError(f"OrthoView: images must be at least 2 x 2, got {depth.shape}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "cam_from_world", T)
        object.__setattr__(self, "image", image)
        object.__setattr__(self, "depth", depth)


@dataclass(frozen=True, eq=False)
class OrthoResult:
    """Per cell (N,): ``rgba`` (N, 4) uint8 (alpha 255 where a view saw the cell, else all 0),
    ``best_view`` (N,) int32 index into the views (-1: none), ``num_views`` (N,) uint16 views
    that saw the cell (the coverage map); ``view_gain`` (V, 3) float64 gains divided out of each
    view's colours (ones without exposure correction)."""

    rgba: np.ndarray
    best_view: np.ndarray
    num_views: np.ndarray
    view_gain: np.ndarray


class _Prepared:
    """Flat per-view arrays used while sampling: depth, image, feather."""

    def __init__(self, view: OrthoView, feather_px: float):
        self.H, self.W = view.depth.shape
        self.R = view.cam_from_world[:3, :3]
        self.t = view.cam_from_world[:3, 3]
        self.K = view.K
        self.center = -self.R.T @ self.t
        self.focal = 0.5 * (view.K[0, 0] + view.K[1, 1])
        depth = np.asarray(view.depth, np.float32)
        valid = np.isfinite(depth) & (depth > 0)
        self.depth = np.where(valid, depth, 0).ravel()
        self.image = view.image.reshape(-1, 3)
        if feather_px > 0:
            padded = np.pad(valid, 1).astype(np.uint8)
            dist = cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
            self.feather = np.clip(dist / feather_px, 0, 1).astype(np.float32).ravel()
        else:
            self.feather = valid.astype(np.float32).ravel()


def _sample(view: _Prepared, points: np.ndarray, up: np.ndarray, config: OrthoConfig
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Of world ``points`` (n, 3): indices (m,) of those the view sees, their colours (m, 3)
    float32 (0-255) and log blend weights (m,) float64 (module doc)."""
    cam = points @ view.R.T + view.t
    z = cam[:, 2]
    front = np.flatnonzero(z > 0)
    cam, z = cam[front], z[front]
    pixel = cam @ view.K.T
    u, v = pixel[:, 0] / z, pixel[:, 1] / z
    inside = (u >= 0) & (u <= view.W - 1) & (v >= 0) & (v <= view.H - 1)
    idx, u, v, z = front[inside], u[inside], v[inside], z[inside]

    x0 = np.minimum(np.floor(u), view.W - 2)
    y0 = np.minimum(np.floor(v), view.H - 2)
    fx, fy = (u - x0).astype(np.float32), (v - y0).astype(np.float32)
    base = y0.astype(np.int64) * view.W + x0.astype(np.int64)
    taps = base[:, None] + np.array([0, 1, view.W, view.W + 1])
    weights = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], axis=1)
    d = view.depth[taps]
    zf = z.astype(np.float32)[:, None]
    weights *= (d > 0) & (np.abs(d - zf) <= np.float32(config.depth_tolerance) * zf)
    total = weights.sum(axis=1)
    seen = total >= np.float32(config.min_surface_weight) * np.float32(1 - 1e-6)
    idx, taps, z = idx[seen], taps[seen], z[seen]
    weights = weights[seen] / total[seen, None]

    colors = np.einsum("nk,nkc->nc", weights, view.image[taps].astype(np.float32))
    feather = np.einsum("nk,nk->n", weights, view.feather[taps])
    ray = view.center - points[idx]
    cos = (ray @ up) / np.linalg.norm(ray, axis=1)
    score = (config.nadir_power * np.log(np.maximum(cos, MIN_COS))
             + config.resolution_power * np.log(view.focal / z)
             + np.log(np.maximum(feather, np.float32(1e-30)).astype(np.float64)))
    return idx, colors, config.sharpness * score


def as_ortho_views(views) -> list[OrthoView]:
    """``views`` as OrthoViews: each an OrthoView or a tuple (K, cam_from_world, image, depth)."""
    out = []
    for j, view in enumerate(views):
        if isinstance(view, OrthoView):
            out.append(view)
        elif isinstance(view, (tuple, list)) and len(view) == 4:
            out.append(OrthoView(*view))
        else:
            raise TypeError(f"views[{j}] must be an OrthoView or a tuple (K, cam_from_world, "
                            f"image, depth), got {type(view).__name__}")
    return out


def _check_points(points_world, up, config) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points_world, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_world must be (N, 3), got shape {points.shape}")
    if not isinstance(config, OrthoConfig):
        raise TypeError(f"config must be an OrthoConfig, got {type(config).__name__}")
    up = np.asarray(up, np.float64)
    if up.shape != (3,) or not np.linalg.norm(up) > 0:
        raise ValueError(f"up must be a non-zero (3,) vector, got {up!r}")
    return points, up / np.linalg.norm(up)


def _check_inputs(points_world, views, up, config) -> tuple[np.ndarray, list, np.ndarray]:
    points, up = _check_points(points_world, up, config)
    return points, as_ortho_views(views), up


def _chunks(n: int, size: int):
    for start in range(0, n, size):
        yield start, min(n, start + size)


def estimate_view_gains(points_world, views: Iterable, up,
                        config: OrthoConfig = OrthoConfig()) -> np.ndarray:
    """(V, 3) float64 per-view, per-channel gains from cells ``points_world`` (N, 3) seen by
    several views (module doc, "Exposure"); ones where a view has too few observations.
    ``views`` as in ``ortho_colors``, or any iterable of them (e.g. a generator that reads each
    view when asked: one view is held at a time)."""
    points, up = _check_points(points_world, up, config)
    stride = max(1, math.ceil(len(points) / config.exposure_sample_cells))
    sample = points[::stride]
    cells, view_ids, colors = [], [], []
    num_views = 0
    for j, view in enumerate(views):
        num_views += 1
        prepared = _Prepared(as_ortho_views([view])[0], config.feather_px)
        for start, stop in _chunks(len(sample), config.chunk_cells):
            idx, col, _ = _sample(prepared, sample[start:stop], up, config)
            cells.append(idx + start)
            view_ids.append(np.full(len(idx), j))
            colors.append(col)
    log_gain = np.zeros((num_views, 3))
    if not cells or not sum(len(c) for c in cells):
        return np.exp(log_gain)
    cell, view_id = np.concatenate(cells), np.concatenate(view_ids)
    color = np.concatenate(colors).astype(np.float64)
    usable = (color >= EXPOSURE_MIN_DN) & (color <= EXPOSURE_MAX_DN)
    log_color = np.log(np.maximum(color, 1.0))
    order = np.argsort(view_id, kind="stable")
    bounds = np.searchsorted(view_id[order], np.arange(num_views + 1))
    for c in range(3):
        ok = usable[:, c]
        count = np.bincount(cell[ok], minlength=len(sample))
        ok &= count[cell] >= 2
        counts = np.bincount(view_id[ok], minlength=num_views)
        estimated = counts >= EXPOSURE_MIN_SAMPLES
        if not estimated.any():
            continue
        for _ in range(config.exposure_iterations):
            corrected = log_color[:, c] - log_gain[view_id, c]
            total = np.bincount(cell[ok], corrected[ok], minlength=len(sample))
            deviation = corrected - total[cell] / np.maximum(count[cell], 1)
            step = np.zeros(num_views)
            for j in np.flatnonzero(estimated):
                rows = order[bounds[j]:bounds[j + 1]]
                step[j] = np.median(deviation[rows[ok[rows]]])
            step[estimated] -= step[estimated].mean()
            log_gain[:, c] += step
            if np.abs(step).max() < EXPOSURE_TOL:
                break
    return np.exp(log_gain)


def ortho_colors(points_world, views: Sequence[OrthoView], up,
                 config: OrthoConfig = OrthoConfig(), view_gain=None) -> OrthoResult:
    """Orthophoto colours of the cells ``points_world`` (N, 3) float64 from ``views``; cells
    with non-finite coordinates (e.g. DSM cells without a height) are seen by no view.

    ``views``: OrthoViews or tuples (K, cam_from_world, image, depth) (``OrthoView``'s fields).
    ``up`` (3,): the world's up direction. ``view_gain`` (V, 3): gains to divide out of each
    view's colours; None estimates them with ``estimate_view_gains`` when
    ``config.exposure_correction`` (else ones). See the module doc for visibility, weights and
    blending.
    """
    points, views, up = _check_inputs(points_world, views, up, config)
    num_cells, num_views = len(points), len(views)
    if view_gain is None:
        view_gain = (estimate_view_gains(points, views, up, config) if config.exposure_correction
                     else np.ones((num_views, 3)))
    view_gain = np.asarray(view_gain, np.float64)
    if view_gain.shape != (num_views, 3) or not (view_gain > 0).all():
        raise ValueError(f"view_gain must be ({num_views}, 3) and positive, "
                         f"got shape {view_gain.shape}")

    max_log = np.full(num_cells, -np.inf)
    weight_sum = np.zeros(num_cells)
    color_sum = np.zeros((num_cells, 3))
    best = np.full(num_cells, -1, np.int32)
    count = np.zeros(num_cells, np.uint16)
    for j, view in enumerate(views):
        prepared = _Prepared(view, config.feather_px)
        inverse_gain = (1.0 / view_gain[j]).astype(np.float32)
        for start, stop in _chunks(num_cells, config.chunk_cells):
            idx, col, log_w = _sample(prepared, points[start:stop], up, config)
            idx += start
            old = max_log[idx]
            new = np.maximum(old, log_w)
            rescale = np.exp(old - new)
            w = np.exp(log_w - new)
            weight_sum[idx] = weight_sum[idx] * rescale + w
            color_sum[idx] = color_sum[idx] * rescale[:, None] + w[:, None] * (col * inverse_gain)
            best[idx] = np.where(log_w > old, j, best[idx])
            max_log[idx] = new
            count[idx] = np.minimum(count[idx].astype(np.int64) + 1, np.iinfo(np.uint16).max)

    rgba = np.zeros((num_cells, 4), np.uint8)
    seen = count > 0
    rgb = color_sum[seen] / weight_sum[seen, None]
    rgba[seen, :3] = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    rgba[seen, 3] = 255
    return OrthoResult(rgba, best, count, view_gain)
