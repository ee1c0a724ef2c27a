"""The settings of ``d2hc sfm`` (``SfmOptions``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

PERSPECTIVE_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV",
                      "FULL_OPENCV")
"""COLMAP lens models whose terms share meanings (a pinhole, then radial and tangential
terms): only these are widened into one another (``pipeline.sfm.lens``)."""


@dataclass(frozen=True)
class SfmOptions:
    """Settings of ``d2hc sfm``."""

    max_size_px: int = 1600
    """Longest side of the copies that features are found on and that MVS reads."""
    matcher: Literal["auto", "exhaustive", "spatial", "sequential"] = "auto"
    """auto: exhaustive up to exhaustive_max_photos, else spatial (GPS) or sequential."""
    exhaustive_max_photos: int = 60
    """Largest set matched exhaustively under matcher=auto."""
    spatial_neighbors: int = 30
    """Spatial matching: each photo is matched with this many nearest photos by GPS."""
    mapper: Literal["incremental", "global"] = "incremental"
    """COLMAP's incremental mapper, or GLOMAP's global one."""
    camera_model: str = "SIMPLE_RADIAL"
    """The lens model every camera is mapped with (undistorted by ``d2hc run``)."""
    refine_camera_model: str | None = "OPENCV"
    """After mapping, every camera is widened to this lens model and refined in a final bundle
    adjustment, kept when plausible (``pipeline.sfm.lens``: on caliterra's compact camera the
    tie points' within 0.25% rises with it); None: the mapped lens stays."""
    refine_principal_point: bool = True
    """The final adjustment also refines the principal point (a decentred lens)."""
    max_num_features: int = 8192
    """SIFT features per photo at most."""
    gps_accuracy_m: float = 10.0
    """RANSAC threshold of the GPS alignment: consumer GPS in photos' EXIF is off by metres
    (caliterra's compact camera: ~10 m between consecutive photos)."""
    random_seed: int = 0
    """Seed of COLMAP's random sampling (pair verification's RANSAC and the mapper's); -1, as
    COLMAP's own default: a new seed from the clock each run (12 small photos then registered
    12 on one run and 3 on another). Seeded, a run with ``num_threads`` 1 gives the same model
    bit for bit every time; with more threads COLMAP's threads sum in varying order (camera
    centres of the 12 test photos within 2 mm, once 0.5 m, of each other)."""
    num_threads: int = -1
    """Threads of every COLMAP step (-1: all cores; on Dask, each task's share of its host's
    cores)."""
    parallel: Literal["auto", "local", "dask"] = "auto"
    """Where copies, features and matching run: local (this process, COLMAP's threads), dask
    (batches as tasks of a Dask cluster, ``pipeline.sfm.parallel``), or auto: dask on the
    cluster of a scheduler address, else local. Why (``bench/sfm_parallel.py``, 40 caliterra
    photos, copies at 1600 px, 2 cores): on one machine COLMAP already keeps every core busy in
    feature extraction (2 threads runnable 88 % of the time) and in matching, so a LocalCluster
    can only add the copies, a sequential loop locally (14 s of 84 s), against its 3 s start
    and the merge. Measured on a quiet machine: with 2 single-threaded workers, copies +
    features took 1.02x and matching 1.65x the local time (45.6 / 64.6 s against 44.9 / 39.0
    s). The batches pay where there are more cores than one machine's: a cluster of several
    machines. Every path registered the same 40 of 40 photos. Mapping stays local."""
    feature_batch_photos: int = 4
    """Dask: photos per copies-and-features task."""
    match_batch_pairs: int = 64
    """Dask: image pairs per matching task."""

    def __post_init__(self) -> None:
        if self.max_size_px < 64:
            raise ValueError(f"sfm max_size_px must be >= 64, got {self.max_size_px}")
        if self.matcher not in ("auto", "exhaustive", "spatial", "sequential"):
            raise ValueError(f"sfm matcher must be auto, exhaustive, spatial or sequential, got "
                             f"{self.matcher!r}")
        if self.mapper not in ("incremental", "global"):
            raise ValueError(f"sfm mapper must be incremental or global, got {self.mapper!r}")
        if self.refine_camera_model is not None and \
                self.refine_camera_model not in PERSPECTIVE_MODELS:
            raise ValueError(f"sfm refine_camera_model must be one of "
                             f"{', '.join(PERSPECTIVE_MODELS)} or none, got "
                             f"{self.refine_camera_model!r}")
        if not self.gps_accuracy_m > 0:
            raise ValueError(f"sfm gps_accuracy_m must be > 0, got {self.gps_accuracy_m}")
        if self.parallel not in ("auto", "local", "dask"):
            raise ValueError(f"sfm parallel must be auto, local or dask, got {self.parallel!r}")
        if self.random_seed < -1:
            raise ValueError(f"sfm random_seed must be >= 0 (or -1: from the clock), got "
                             f"{self.random_seed}")
        for name in ("feature_batch_photos", "match_batch_pairs"):
            if getattr(self, name) < 1:
                raise ValueError(f"sfm {name} must be >= 1, got {getattr(self, name)}")
