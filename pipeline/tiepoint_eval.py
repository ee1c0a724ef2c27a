"""A run's depth maps against the SfM tie points of its COLMAP scene, without ground truth
(``d2hc eval --tiepoints OUT``).

The run folder says what to read: ``OUT/run.json`` names the scene, the store's resolved config
how the run sized its views (``scene.max_size_px``, ``scene.size_multiple``), and the store's
scene fingerprint that the scene read again is the one the run read. The tie points are the
points3D of the sparse model the run read (the scene's own, or the undistorted one in
``OUT/work/undistorted`` for a model with lens distortion) seen by at least
``MIN_TRACK_LENGTH`` images, moved into the scene's coordinates by the shift between the
model's and the views' poses (``model_to_scene_shift``: the recentring, whatever else
``Scene.world_offset`` holds, such as a georeferenced workspace's offset). Per view,
``fusion.tiepoints.view_errors`` scores the raw depth (``depth``), the filtered depth
(``filtered_depth`` where ``mask``: its ``share_with_depth`` is the share of tie points the
filter kept) and the flat-plane oracle; the overall figures pool every (view, tie point) pair.
Tie points carry their own error: each one's depth standard deviation in each view comes from
its triangulation (``fusion.tiepoints.triangulation_covariances``, image noise from the model's
residuals), which gives the ceiling an exact depth map would reach and a second score on the
precise tie points alone (``PRECISE_REL_SIGMA``).
When the run has its merged cloud (``OUT/merged.ply``), ``cloud`` scores it at the tie points
(``fusion.tiepoint_cloud``): the share of fused points near a tie point that lie within tau of
its surface (a plane through its neighbouring tie points), tau one ground sample distance of
the run (the median over views of the filtered median depth over the focal length) unless
given. Nothing in ``OUT`` is written, except that a distorted model whose undistorted copy in
``OUT/work`` is gone is undistorted there again (as resuming the run would).
"""

from __future__ import annotations

import os
from pathlib import Path, PurePosixPath

import numpy as np

from fusion.tiepoint_cloud import cloud_precision_at_tiepoints
from fusion.tiepoints import (PLANE, REL_THRESHOLDS, depth_sigmas, error_summary,
                              exact_map_shares, pixel_sigma, triangulation_covariances,
                              view_errors)
from pipeline.scene import Scene

MIN_TRACK_LENGTH = 3
"""A tie point is an SfM point observed by at least this many images."""
MAPS = ("depth", "filtered_depth")
"""The run's depth maps that are scored, in table order; the oracle is scored where the first
has depth."""
CLOUD_PLANE_NEIGHBORS = 8
"""A tie point's surface is the plane through this many nearest other tie points (a scene with
no more tie points than this gets no cloud score)."""
RECORDED_BEFORE_MARGIN = 0.25
"""``scene.depth_range_margin`` of runs recorded before the setting existed (the COLMAP reader's
fixed x0.75 / x1.25), so that their scene reads again as they read it."""
PRECISE_REL_SIGMA = 0.001
"""A tie point counts as precise in a view where its own depth standard deviation (from its
triangulation) is at most this share of its depth: an exact depth map would find 98.8% of such
points within 0.25%."""
PRINTED_VIEWS = 50
"""``tiepoint_table`` lists at most this many views (the JSON holds all)."""


def _run_scene(out: Path):
    """(scene folder, the scene as the run read it, the store) of the run folder ``out``."""
    from configs.loader import build_dataclass
    from pipeline.config import SceneSection
    from pipeline.fingerprint import scene_fingerprint
    from pipeline.scene.readers import detect_layout, read_run_scene
    from pipeline.run_folder import RUN_STATE_FILE, WORK_DIR, read_run_state
    from pipeline.stages.registry import REGISTRY
    from pipeline.store import RunStore

    state_path = out / RUN_STATE_FILE
    state = read_run_state(out) if out.is_dir() else None
    if state is None:
        raise ValueError(f"{state_path}: not found; expected the run folder of a d2hc run "
                         "(d2hc run SCENE OUT writes it)")
    if not isinstance(state, dict) or not isinstance(state.get("scene"), str):
        raise ValueError(f"{state_path}: no 'scene' field; expected the scene folder the run read")
    try:
        store = RunStore.open(out, REGISTRY)
    except FileNotFoundError as exc:
        raise ValueError(f"{out / 'store.zarr'}: no run store; expected the run's depth maps "
                         "(d2hc run SCENE OUT writes them)") from exc
    scene_path = Path(state["scene"])
    layout = detect_layout(scene_path)
    if layout != "colmap":
        raise ValueError(f"{scene_path}: a {layout} scene has no SfM tie "
                         "points; --tiepoints expects a COLMAP scene (cameras, images and "
                         "points3D .bin|txt in sparse/, sparse/0/ or the folder itself)")
    recorded_section = {"depth_range_margin": RECORDED_BEFORE_MARGIN,
                        **(store.config.get("scene") or {})}
    section = build_dataclass(SceneSection, recorded_section,
                              where=f"{store.zarr_path} config scene")
    scene = read_run_scene(scene_path, section, work_dir=out.resolve() / WORK_DIR)
    recorded = store.recorded_fingerprints().get("infer", {}).get("scene")
    if recorded != scene_fingerprint(scene):
        raise ValueError(f"{scene_path}: differs from the scene the run {out} was made of (its "
                         "cameras, sizes or pairs changed); expected the run's scene as it was")
    return scene_path, scene, store


def _model_folders(scene: Scene, scene_path: Path, out: Path) -> tuple[Path, Path]:
    """(model folder, image folder) of the sparse model the run read: the undistorted one in
    ``OUT/work`` when the scene's views are its images, else the scene's own."""
    from pipeline.scene.readers.colmap import UNDISTORTED_DIR, find_colmap_model
    from pipeline.run_folder import WORK_DIR

    undistorted = out.resolve() / WORK_DIR / UNDISTORTED_DIR
    root = (undistorted if all(Path(v.image_path).is_relative_to(undistorted)
                               for v in scene.views) else scene_path)
    model_dir, image_dir = find_colmap_model(root)
    return model_dir, image_dir


def model_to_scene_shift(model_cams_from_world, scene_cams_from_world, where: Path
                         ) -> np.ndarray:
    """(3,) ``s`` with scene point = model point - s, from (N, 4, 4) poses of the same images in
    the model and in the scene (``Scene.recentred``: ``t_scene = t_model + R s``); ValueError
    when the poses differ by more than one translation."""
    model = np.asarray(model_cams_from_world, dtype=np.float64)
    scene = np.asarray(scene_cams_from_world, dtype=np.float64)
    R = model[:, :3, :3]
    shifts = np.einsum("nji,nj->ni", R, scene[:, :3, 3] - model[:, :3, 3])
    shift = np.median(shifts, axis=0)
    scale = 1.0 + np.abs(model[:, :3, 3]).max()
    if (not np.allclose(R, scene[:, :3, :3], atol=1e-9)
            or np.abs(shifts - shift).max() > 1e-9 * scale):
        raise ValueError(f"{where}: the model's poses differ from the scene's by more than one "
                         "translation; expected the model the run read")
    return shift


def _tracked_points(rec, min_track_length: int) -> list:
    """The model's points3D seen by at least ``min_track_length`` images, by point id: the tie
    points, in the order ``read_tie_points`` and ``tie_point_covariances`` give them."""
    return [point for _, point in sorted(rec.points3D.items(), key=lambda item: item[0])
            if point.track.length() >= min_track_length]


def tie_point_covariances(rec, min_track_length: int = MIN_TRACK_LENGTH
                          ) -> tuple[np.ndarray, float]:
    """(covariances (P, 3, 3), sigma_px): each tie point's triangulation covariance
    (``fusion.tiepoints.triangulation_covariances``; the order of ``read_tie_points``) from all
    its observations in the model ``rec`` (a ``pycolmap.Reconstruction``), with the image noise
    ``sigma_px`` that the residuals of every tracked point of the model give
    (``fusion.tiepoints.pixel_sigma``)."""
    image_ids = sorted(i for i, img in rec.images.items() if img.has_pose)
    slot = {i: k for k, i in enumerate(image_ids)}
    K = np.stack([np.asarray(rec.cameras[rec.images[i].camera_id].calibration_matrix())
                  for i in image_ids]).reshape(-1, 3, 3)
    cams = np.tile(np.eye(4), (len(image_ids), 1, 1))
    for i in image_ids:
        cams[slot[i], :3, :4] = rec.images[i].cam_from_world().matrix()
    points = _tracked_points(rec, 2)   # every point with a residual feeds the noise estimate
    xyz = np.array([p.xyz for p in points], dtype=np.float64).reshape(-1, 3)
    point_idx, image_idx, observed = [], [], []
    for k, point in enumerate(points):
        for element in point.track.elements:
            point_idx.append(k)
            image_idx.append(slot[element.image_id])
            observed.append(rec.images[element.image_id].points2D[element.point2D_idx].xy)
    point_idx, image_idx = np.asarray(point_idx, np.int64), np.asarray(image_idx, np.int64)
    observed = np.asarray(observed, dtype=np.float64).reshape(-1, 2)
    sigma_px = pixel_sigma(xyz, point_idx, image_idx, observed, K, cams)
    covariances = triangulation_covariances(xyz, point_idx, image_idx, K, cams, sigma_px)
    tie = np.array([p.track.length() >= min_track_length for p in points], dtype=bool)
    return covariances[tie], sigma_px


def read_tie_points(scene: Scene, model_dir: Path, image_dir: Path,
                    min_track_length: int = MIN_TRACK_LENGTH, rec=None):
    """(points_world (P, 3), point_idx (M,), view_idx (M,)): the model's points seen by at
    least ``min_track_length`` images, in scene coordinates, and each (point, view)
    observation by a view of ``scene`` (views matched by image file). ``rec``: the model in
    ``model_dir`` when already loaded (``pycolmap.Reconstruction``)."""
    if rec is None:
        from pipeline.pycolmap_import import pycolmap

        rec = pycolmap.Reconstruction(str(model_dir))
    view_of_name = {PurePosixPath(Path(v.image_path).relative_to(image_dir)).as_posix(): k
                    for k, v in enumerate(scene.views)}
    view_of_image = {i: view_of_name[img.name] for i, img in rec.images.items()
                     if img.name in view_of_name}
    xyz, point_idx, view_idx = [], [], []
    for point in _tracked_points(rec, min_track_length):
        views = sorted({view_of_image[e.image_id] for e in point.track.elements
                        if e.image_id in view_of_image})
        point_idx.extend([len(xyz)] * len(views))
        view_idx.extend(views)
        xyz.append(point.xyz)
    if not xyz:
        raise ValueError(f"{model_dir}: no point of points3D is seen by {min_track_length} or "
                         "more registered images; expected an SfM model with tie points")
    images = sorted(view_of_image)
    shift = model_to_scene_shift(
        [np.vstack([rec.images[i].cam_from_world().matrix(), [0, 0, 0, 1]]) for i in images],
        [scene.views[view_of_image[i]].cam_from_world for i in images], model_dir)
    points = np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - shift
    return points, np.asarray(point_idx, np.int64), np.asarray(view_idx, np.int64)


def _view_maps(store, v: int) -> dict[str, np.ndarray] | str:
    """The view's maps by name (``filtered_depth`` 0 outside ``mask``), or why there are none."""
    from pipeline.store import CorruptChunkError

    for stage in ("infer", "filter"):
        if not store.is_done(stage, v):
            return f"{stage} not done"
    try:
        depth, filtered, mask = (store.read(n, v) for n in ("depth", "filtered_depth", "mask"))
    except CorruptChunkError as exc:
        return str(exc)
    return {"depth": depth, "filtered_depth": np.where(mask, filtered, 0.0)}


def run_gsd(scene: Scene, store) -> float | None:
    """The run's ground sample distance: the median over filtered views of their kept pixels'
    median depth over the focal length (None when no view kept a pixel)."""
    found = []
    for v, view in enumerate(scene.views):
        depth = (store.done_record("filter", v) or {}).get("median_depth")
        if depth:
            found.append(depth / float(view.K[0, 0]))
    return float(np.median(found)) if found else None


def cloud_at_tiepoints(out: Path, scene: Scene, store, points: np.ndarray,
                       tau_m: float | None = None) -> dict | None:
    """``fusion.tiepoint_cloud`` on ``OUT/merged.ply`` (moved into scene coordinates) at tau
    ``tau_m`` (default: ``run_gsd``), plus ``tau_source``; None without a merged cloud or with
    ``CLOUD_PLANE_NEIGHBORS`` tie points or fewer."""
    from pipeline.io.ply import read_ply

    merged = out / "merged.ply"
    tau = tau_m if tau_m is not None else run_gsd(scene, store)
    if not merged.is_file() or tau is None or len(points) <= CLOUD_PLANE_NEIGHBORS:
        return None
    cloud = read_ply(merged).points - np.asarray(scene.world_offset, dtype=np.float64)
    found = cloud_precision_at_tiepoints(cloud, points, tau, CLOUD_PLANE_NEIGHBORS)
    return {**found, "tau_source": "given" if tau_m is not None else "1 GSD"}


def evaluate_tiepoints(out: str | os.PathLike, min_track_length: int = MIN_TRACK_LENGTH,
                       cloud_tau_m: float | None = None) -> dict:
    """The run's depth maps at the tie points of its scene, per view and pooled over views.

    Returns ``{"run", "scene", "model", "min_track_length", "thresholds", "num_tie_points",
    "num_observations", "num_views", "skipped_views", "overall", "tie_point_noise",
    "per_view", "cloud"}``:
    ``cloud`` is ``cloud_at_tiepoints`` (tau ``cloud_tau_m``, default one GSD) or None;
    ``tie_point_noise`` holds the model's image noise ``sigma_px``, the median relative depth
    standard deviation of the scored tie points (``tie_point_covariances``), the shares an
    exact depth map would score (``exact_maps``) and ``precise``: ``overall`` on the (view, tie
    point) pairs whose own relative depth standard deviation is at most ``PRECISE_REL_SIGMA``;
    ``overall`` and
    each ``per_view`` entry (``view``, ``name``, ``num_observed``) hold an
    ``fusion.tiepoints.error_summary`` for each of ``MAPS`` and for ``"plane"``;
    ``skipped_views`` lists the views without maps (``view``, ``name``, ``reason``).
    ValueError (one line, naming the file) when ``out`` holds no run or its scene no sparse model.
    """
    out = Path(out)
    scene_path, scene, store = _run_scene(out)
    from pipeline.pycolmap_import import pycolmap

    model_dir, image_dir = _model_folders(scene, scene_path, out)
    rec = pycolmap.Reconstruction(str(model_dir))
    points, point_idx, view_idx = read_tie_points(scene, model_dir, image_dir, min_track_length,
                                                  rec)
    covariances, sigma_px = tie_point_covariances(rec, min_track_length)
    order = np.argsort(view_idx, kind="stable")
    bounds = np.searchsorted(view_idx[order], np.arange(len(scene) + 1))
    names = (*MAPS, PLANE)
    pooled = {name: [] for name in names}
    pooled_sigma, per_view, skipped = [], [], []
    for v, view in enumerate(scene.views):
        maps = _view_maps(store, v)
        if isinstance(maps, str):
            skipped.append({"view": v, "name": view.name, "reason": maps})
            continue
        observed = point_idx[order[bounds[v]:bounds[v + 1]]]
        scored = view_errors(points[observed], view.K, view.cam_from_world, maps,
                             oracle_on=MAPS[0])
        errors = scored.errors
        pooled_sigma.append(depth_sigmas(covariances[observed[scored.index]],
                                         view.cam_from_world) / scored.tie_depth)
        for name in names:
            pooled[name].append(errors[name])
        per_view.append({"view": v, "name": view.name, "num_observed": len(observed),
                         **{name: error_summary(errors[name]) for name in names}})
    pooled = {name: np.concatenate(found) if found else np.zeros(0)
              for name, found in pooled.items()}
    rel_sigma = np.concatenate(pooled_sigma) if pooled_sigma else np.zeros(0)
    overall = {name: error_summary(pooled[name]) for name in names}
    precise = rel_sigma <= PRECISE_REL_SIGMA
    scored_first = ~np.isnan(pooled[MAPS[0]])
    return {"run": str(out), "scene": str(scene_path), "model": str(model_dir),
            "min_track_length": int(min_track_length), "thresholds": list(REL_THRESHOLDS),
            "num_tie_points": len(points), "num_observations": len(point_idx),
            "num_views": len(per_view), "skipped_views": skipped, "overall": overall,
            "tie_point_noise": {
                "sigma_px": sigma_px,
                "median_rel_depth_sigma": (float(np.median(rel_sigma[scored_first]))
                                           if scored_first.any() else float("nan")),
                "exact_maps": exact_map_shares(rel_sigma[scored_first]),
                "precise_rel_sigma": PRECISE_REL_SIGMA,
                "precise": {name: error_summary(pooled[name][precise]) for name in names}},
            "per_view": per_view,
            "cloud": cloud_at_tiepoints(out, scene, store, points, cloud_tau_m)}


def _pct(value: float) -> str:
    return "-" if np.isnan(value) else f"{100 * value:.1f}"


def tiepoint_table(result: dict) -> str:
    """``evaluate_tiepoints``' result as text: the overall table (shares in %), then one line
    per view (at most ``PRINTED_VIEWS``): each map's share within the largest threshold and the
    share of the view's tie points the filtered depth kept."""
    labels = {"depth": "depth", "filtered_depth": "filtered depth", PLANE: "plane (oracle)"}
    pcts = [f"{t * 100:g}" for t in result["thresholds"]]
    top = pcts[-1]
    heads = ["points", "w/ depth %", *(f"<={p}% " for p in pcts), f">{top}% ", "median rel"]
    lines = [f"tie points (track >= {result['min_track_length']}): {result['num_tie_points']} "
             f"points, {result['num_observations']} observations, {result['num_views']} views "
             f"scored, {len(result['skipped_views'])} without maps",
             " " * 16 + "".join(f"{h:>11}" for h in heads)]

    def row(label: str, s: dict) -> str:
        cells = [str(s["num_points"]), _pct(s["share_with_depth"]),
                 *(_pct(s[f"within_{p}pct"]) for p in pcts), _pct(s[f"over_{top}pct"]),
                 f"{s['median_rel_error']:.2e}"]
        return label + "".join(f"{c:>11}" for c in cells)

    for name, s in result["overall"].items():
        lines.append(row(f"{labels.get(name, name):16}", s))
    noise = result.get("tie_point_noise")
    if noise:
        exact = noise["exact_maps"]
        lines.append(f"{'exact maps':16}{'':>11}{'':>11}"
                     + "".join(f"{_pct(exact[f'within_{p}pct']):>11}" for p in pcts)
                     + f"   (the ceiling: tie points' own error, image noise "
                     f"{noise['sigma_px']:.2f} px, median depth sd "
                     f"{100 * noise['median_rel_depth_sigma']:.3f}%)")
        limit = f"{100 * noise['precise_rel_sigma']:g}%"
        lines.append(f"precise tie points (own depth sd <= {limit}):")
        for name, s in noise["precise"].items():
            lines.append(row(f"  {labels.get(name, name):14}", s))
    cloud = result.get("cloud")
    if cloud:
        lines.append(f"fused cloud near tie points (tau {cloud['tau']:.3g}, {cloud['tau_source']}):"
                     f" {cloud['num_near']} points near {cloud['num_tie_points_near']} tie "
                     f"points, {_pct(cloud['precision'])}% within tau of their surface")
    names = list(result["overall"])
    lines += ["", f"{'view':24}{'points':>8}"
              + "".join(f"{labels.get(n, n) + ' <=' + top + '%':>24}" for n in names)
              + f"{'kept by filter %':>18}"]
    for entry in result["per_view"][:PRINTED_VIEWS]:
        lines.append(f"{entry['name'][:23]:24}{entry['num_observed']:>8}"
                     + "".join(f"{_pct(entry[n][f'within_{top}pct']):>24}" for n in names)
                     + f"{_pct(entry['filtered_depth']['share_with_depth']):>18}")
    if len(result["per_view"]) > PRINTED_VIEWS:
        lines.append(f"... and {len(result['per_view']) - PRINTED_VIEWS} more views (in the JSON)")
    return "\n".join(lines)
