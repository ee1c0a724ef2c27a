"""The lens after mapping: each camera widened to a fuller model and refined in one final
bundle adjustment (``refine_lens``).

Why: the incremental mapper is most robust with few lens terms (SIMPLE_RADIAL registers every
photo of small, low-resolution blocks where OPENCV fails), but a consumer camera's lens is
decentred. On the caliterra survey's compact camera, OPENCV with the principal point refined
after mapping brings the mean reprojection error from 0.53 to 0.31 px on 40 photos at 1600 px
and from 0.21 to 0.17 px on 12 at 480 px, and both blocks find the same lens (principal point
+29 / +19 px of 1600 from the centre, p1 0.003, p2 0.006, fx = fy to 1e-4). Left in the
model, that residual distortion bends the epipolar lines the depth network searches along: on
the 40-photo block at 768 px the share of tie points whose depth the maps reproduce within
0.25% rose from 0.790 to 0.929 with the refined lens (README, "Coarse to fine").

Convention: parameters by COLMAP's names (``Camera.params_info``). Widening keeps the names the
target shares with the source, takes ``fx`` and ``fy`` from ``f`` and ``k1`` from ``k``, and
starts every other term at zero; the projection is then unchanged before the adjustment.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from pipeline.pycolmap_import import pycolmap
from pipeline.sfm.options import PERSPECTIVE_MODELS

log = logging.getLogger("d2hc.sfm")

MAX_PRINCIPAL_OFFSET = 0.1
"""A refined principal point further than this share of the image's width / height from its
centre is implausible for a photo's camera: the mapped camera is kept."""

MAX_FOCAL_ASPECT = 0.02
"""Refined ``fx`` and ``fy`` that differ by more than this share: not a photo's square pixels."""

MAX_EXTRA_PARAM = 1.0
"""Distortion terms beyond this are bogus (COLMAP's own check, ``Camera.has_bogus_params``)."""


@dataclass(frozen=True)
class LensRefinement:
    """What ``refine_lens`` did (``d2hc_sfm.json``'s ``lens_refinement``)."""

    mapped: list[dict]
    """Each camera as mapped: {camera_id, model, params}."""
    refined: list[dict]
    """Each camera after the final adjustment, kept or not."""
    reprojection_px: tuple[float, float]
    """Mean reprojection error before and after."""
    kept: bool
    reason: str
    """Why the refined cameras were kept or the mapped ones restored."""


def widened_params(camera: "pycolmap.Camera", model: str) -> list[float]:
    """``camera``'s parameters carried into ``model`` (the projection unchanged when ``model``
    has every term of the camera's: see the module docstring; a simpler ``model`` drops the
    terms it lacks); ValueError when either model is outside ``PERSPECTIVE_MODELS``."""
    for name in (camera.model.name, model):
        if name not in PERSPECTIVE_MODELS:
            raise ValueError(f"lens model {name}: only {', '.join(PERSPECTIVE_MODELS)} can be "
                             "widened")
    have = dict(zip(_names(camera.params_info), (float(x) for x in camera.params)))
    if "f" in have:
        have.setdefault("fx", have["f"])
        have.setdefault("fy", have["f"])
    if "k" in have:
        have.setdefault("k1", have["k"])
    target = pycolmap.Camera.create_from_model_name(1, model, 1.0, camera.width, camera.height)
    names = _names(target.params_info)
    if "f" in names and "f" not in have:      # a fuller source into a simpler target
        have["f"] = (have["fx"] + have["fy"]) / 2
    return [have.get(name, 0.0) for name in names]


def _names(info: str) -> list[str]:
    return [name.strip() for name in info.split(",")]


def _describe(rec: "pycolmap.Reconstruction") -> list[dict]:
    return [{"camera_id": int(cam_id), "model": cam.model.name,
             "params": [float(x) for x in cam.params]}
            for cam_id, cam in sorted(rec.cameras.items())]


def _implausible(camera: "pycolmap.Camera") -> str | None:
    """Why a refined camera is not a photo's lens, or None."""
    if camera.has_bogus_params(0.1, 10.0, MAX_EXTRA_PARAM):
        params = ", ".join(f"{x:.4g}" for x in camera.params)
        return (f"camera {camera.camera_id}: bogus parameters ({params}) "
                f"(focal ratio outside 0.1-10 or a term beyond {MAX_EXTRA_PARAM:g})")
    cx, cy = camera.principal_point_x, camera.principal_point_y
    off = max(abs(cx / camera.width - 0.5), abs(cy / camera.height - 0.5))
    if off > MAX_PRINCIPAL_OFFSET:
        return (f"camera {camera.camera_id}: principal point ({cx:.1f}, {cy:.1f}) is "
                f"{100 * off:.0f}% of the image from its centre (at most "
                f"{100 * MAX_PRINCIPAL_OFFSET:.0f}%)")
    fx, fy = camera.focal_length_x, camera.focal_length_y
    if abs(fx / fy - 1.0) > MAX_FOCAL_ASPECT:
        return (f"camera {camera.camera_id}: fx {fx:.1f} and fy {fy:.1f} differ by more than "
                f"{100 * MAX_FOCAL_ASPECT:.0f}%")
    return None


def refine_lens(rec: "pycolmap.Reconstruction", model: str, principal_point: bool,
                num_threads: int = -1) -> tuple["pycolmap.Reconstruction", LensRefinement]:
    """A copy of ``rec`` with every camera widened to ``model`` and refined (focal lengths,
    distortion and, with ``principal_point``, the principal point) with all poses and points in
    one bundle adjustment, and what was done. The copy is returned when every camera is
    plausible (``_implausible``) and the mean reprojection error did not grow; otherwise ``rec``
    itself, untouched. Cameras of other model families stay as mapped."""
    mapped = _describe(rec)
    before = float(rec.compute_mean_reprojection_error())
    wide_rec = pycolmap.Reconstruction(rec)
    widened = 0
    for cam_id, camera in list(wide_rec.cameras.items()):
        try:
            params = widened_params(camera, model)
        except ValueError as exc:
            log.info("sfm: camera %d stays %s (%s)", cam_id, camera.model.name, exc)
            continue
        wide = pycolmap.Camera.create_from_model_name(cam_id, model, 1.0, camera.width,
                                                      camera.height)
        wide.params = params
        wide_rec.cameras[cam_id] = wide
        widened += 1
    if not widened:
        return rec, LensRefinement(mapped, mapped, (before, before), False,
                                   f"no camera can be widened to {model}")
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = principal_point
    options.print_summary = False
    options.ceres.solver_options.num_threads = num_threads
    pycolmap.bundle_adjustment(wide_rec, options)
    after = float(wide_rec.compute_mean_reprojection_error())
    refined = _describe(wide_rec)
    reasons = [r for r in map(_implausible, wide_rec.cameras.values()) if r]
    if not np.isfinite(after) or after > before:
        reasons.append(f"the mean reprojection error grew from {before:.3f} to {after:.3f} px")
    if reasons:
        reason = "; ".join(reasons) + ": the mapped cameras are kept"
        log.warning("sfm: lens refinement to %s not kept: %s", model, reason)
        return rec, LensRefinement(mapped, refined, (before, after), False, reason)
    reason = (f"{model}{' and the principal point' if principal_point else ''}: mean "
              f"reprojection error {before:.3f} -> {after:.3f} px")
    log.info("sfm: lens refined to %s", reason)
    return wide_rec, LensRefinement(mapped, refined, (before, after), True, reason)
