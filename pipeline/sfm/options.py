"""The settings of ``d2hc sfm`` (``SfmOptions``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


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
    """The lens model of every camera (undistorted by ``d2hc run``)."""
    max_num_features: int = 8192
    """SIFT features per photo at most."""
    gps_accuracy_m: float = 10.0
    """RANSAC threshold of the GPS alignment: consumer GPS in photos' EXIF is off by metres
    (caliterra's compact camera: ~10 m between consecutive photos)."""
    num_threads: int = -1
    """Threads of every COLMAP step (-1: all cores; on Dask, each task's share of its host's
    cores)."""
    parallel: Literal["auto", "local", "dask"] = "auto"
    """Where copies, features and matching run: local (this process, COLMAP's threads), dask
    (batches as tasks of a Dask cluster, ``pipeline.sfm.parallel``), or auto: dask on the
    cluster of a scheduler address, else dask on a LocalCluster when it has 2 task slots or more
    and there are ``dask_min_photos`` photos, else local. Why (``bench/sfm_parallel.py``, 40
    caliterra photos, copies at 1600 px, 2 cores): COLMAP's feature extraction here keeps about
    one core busy whatever its num_threads (1 and 2 threads took the same time) and the copies
    are a sequential loop, so 2 single-threaded workers did copies + features in 0.38 x the local
    time (38.6 s vs 103 s); matching, already multi-threaded in COLMAP, took 0.90 x (within the
    noise of a shared machine); a LocalCluster costs 3-5 s to start, which 12 photos at 480 px
    (3 s of features) do not repay. Mapping stays local; every path registered 40/40."""
    dask_min_photos: int = 16
    """parallel=auto without a scheduler address: the fewest photos for which a LocalCluster is
    started (its 3-5 s start-up against about 1.5 s saved per photo at 1600 px on 2 cores)."""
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
        if not self.gps_accuracy_m > 0:
            raise ValueError(f"sfm gps_accuracy_m must be > 0, got {self.gps_accuracy_m}")
        if self.parallel not in ("auto", "local", "dask"):
            raise ValueError(f"sfm parallel must be auto, local or dask, got {self.parallel!r}")
        for name in ("feature_batch_photos", "match_batch_pairs", "dask_min_photos"):
            if getattr(self, name) < 1:
                raise ValueError(f"sfm {name} must be >= 1, got {getattr(self, name)}")
