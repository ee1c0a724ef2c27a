"""Typed configuration of a run (``configs/pipeline_default.yaml`` holds the defaults).

Sections map onto stages; each stage declares which sections (and fields of others) its
fingerprint in the run store covers (``pipeline.stages.<name>``: ``config_sections``,
``config_fields``, ``config_skipped``), so changing a value refuses to resume a run whose
results it would change:

    config/infer   scene (less scene.crs), model (less model.checkpoint,
                   model.narrow_checkpoint, model.device,
                   model.torch_threads, model.precision, model.compile: the checkpoint's bytes
                   have their own fingerprint; device, threads, precision and compilation
                   change depth only within the fast path's tested bounds; less
                   model.planesweep unless it is the estimator)
    config/filter  filter, ground and scene.crs (view bounds are recorded in the ground frame,
                   which the CRS sets)
    config/tile    tile, and dsm.enabled, dsm.cell_m, dsm.gsd_multiple (tile edges lie on
                   DSM cell edges)
    config/fuse    fuse
    config/merge   merge
    config/dsm     dsm
    config/ortho   ortho

``cluster`` says where tasks run and is never fingerprinted. Values can be overridden from the
command line with ``--set section.key=value``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from fusion.consistency import FilterConfig
from fusion.ortho import OrthoConfig
from model.hypotheses import DepthSampling
from model.narrow import NarrowSampling
from model.inference import REFINEMENTS
from model.precision import Precision
from model.planesweep import PlaneSweepConfig
from pipeline.scene.view_selection import DEPTH_RANGE_MARGIN
from tiling import TilingConfig
from tiling.ground import UpMethod


@dataclass(frozen=True)
class SceneSection:
    """How the scene is read."""

    max_size_px: int | Literal["auto"] | None = "auto"
    """Longest image side the network sees, px (images are resized, never up, then cropped);
    "auto" = the file's size up to 768 px (``pipeline.scene.sizing.AUTO_MAX_SIZE_PX``, the size the
    network is trained for; the run logs what it chose); None = the file's size."""
    size_multiple: int = 4
    """Width and height are cropped to multiples of this (the network needs 4)."""
    crs: str | None = None
    """The coordinate reference system the scene's coordinates are already in ("EPSG:32632",
    or WKT): a projected CRS in metres with Z up (MVSNet cams in UTM, a COLMAP model aligned
    to GPS). Products (LAZ, DSM, orthophoto) are then in its XY with Z up; None = a local
    ground frame from the cameras, and the products' metadata says "local"."""
    depth_range_margin: float = DEPTH_RANGE_MARGIN
    """COLMAP scenes: each view's depth range is its sparse points' 1st-99th percentile
    depths, the lower one times (1 - margin) and the upper one times (1 + margin); COLMAP's own
    is 0.25. A narrower range gives finer depth steps for the same D; depths outside it are lost.
    Other layouts carry their ranges in their cameras."""

    def __post_init__(self) -> None:
        if isinstance(self.size_multiple, bool) or not (isinstance(self.size_multiple, int)
                                                        and self.size_multiple >= 1):
            raise ValueError(f"scene.size_multiple must be an integer >= 1, got "
                             f"{self.size_multiple!r}")
        size = self.max_size_px
        if not (size is None or size == "auto" or (isinstance(size, int)
                                                   and not isinstance(size, bool)
                                                   and size >= self.size_multiple)):
            raise ValueError(f"scene.max_size_px: expected 'auto', null or an integer >= "
                             f"scene.size_multiple ({self.size_multiple}), got {size!r}")
        if self.crs is not None:
            crs_wkt(self.crs)   # validates
        margin = self.depth_range_margin
        if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not 0 <= margin < 1:
            raise ValueError(f"scene.depth_range_margin: expected a number in [0, 1), got "
                             f"{margin!r}")


def crs_wkt(crs: str) -> str:
    """WKT of ``scene.crs``; ValueError unless pyproj reads it as a projected CRS in metres."""
    import pyproj

    try:
        parsed = pyproj.CRS.from_user_input(crs)
    except pyproj.exceptions.CRSError as exc:
        raise ValueError(f"scene.crs: {crs!r} is not a coordinate reference system pyproj "
                         f"knows ({exc})") from exc
    if not parsed.is_projected:
        raise ValueError(f"scene.crs: {crs!r} ({parsed.name}) is not a projected CRS; d2hc "
                         "needs X, Y in metres and Z up (e.g. a UTM zone, EPSG:326xx)")
    units = {axis.unit_name for axis in parsed.axis_info}
    if units - {"metre", "meter"}:
        raise ValueError(f"scene.crs: {crs!r} ({parsed.name}) has axes in {sorted(units)}; "
                         "expected metres")
    return parsed.to_wkt()


@dataclass(frozen=True)
class CoarseToFineSection(NarrowSampling):
    """The coarse-to-fine sweep (``model.inference.CoarseToFineEngine``): the narrow pass's
    ``num_hypotheses`` and ``step_ratio`` (``model.narrow.NarrowSampling``), and how far the
    views are halved for the coarse sweep."""

    coarse_size_px: int = 384
    """The coarse sweep runs on the views halved as often as their longest side stays at least
    this (once at 768 px; the size the network is trained at)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.coarse_size_px < 32:
            raise ValueError(f"model.coarse_to_fine.coarse_size_px must be >= 32, got "
                             f"{self.coarse_size_px}")

    def levels(self, width: int, height: int) -> int:
        """Halvings of a width x height view for the coarse sweep (0: too small for two passes)."""
        longest, count = max(width, height), 0
        while longest // 2 >= self.coarse_size_px:
            longest //= 2
            count += 1
        return count


@dataclass(frozen=True)
class ModelSection:
    """Which depth estimator runs and how."""

    estimator: Literal["network", "planesweep"] = "network"
    """DH-RMVSNet, or the classical ZNCC plane sweep (the baseline every model is measured against)."""
    checkpoint: str | None = None
    """Weights file (ours or the authors' released layout); None = the shipped model."""
    depth: DepthSampling = field(default_factory=DepthSampling)
    """Number and spacing of depth hypotheses over each view's range."""
    num_source_views: int = 4
    """Source views per reference view (its best-ranked neighbours)."""
    prob_radius: int = 1
    """Network: the probability map is the softmax mass of the winner and this many depth
    hypotheses on each side of it (0 = the winner's own probability, as in the paper)."""
    refinement: Literal["none", "local_mean", "parabola"] = "parabola"
    """Network: none (the winner's depth, as in the paper), local_mean (the probability-
    weighted mean depth of the hypotheses within prob_radius of the winner) or parabola (the
    vertex of the parabola through the logits at the winner and its two neighbours)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """auto = CUDA when present, else CPU."""
    precision: Precision = "auto"
    """Network: the convolutions' precision. auto = bf16 on CPUs with AMX / AVX-512-bf16 and on
    CUDA GPUs with native bf16 (fp16 on CUDA 7.x), fp32 elsewhere and whenever the step runs
    eagerly; fp16 needs CUDA. Cost, gate, LSTM state, logits and refinement stay fp32."""
    compile: bool = True
    """Network: compile the depth step with torch.compile (inductor; needs a C++ compiler on
    CPUs). Once per process and image size; eager when false or when compiling fails."""
    torch_threads: int = 0
    """torch intra-op threads per process; 0 = all cores (inside Dask: cores per worker)."""
    planesweep: PlaneSweepConfig = field(default_factory=PlaneSweepConfig)
    """Settings of the plane-sweep estimator (used when estimator = planesweep)."""
    passes: Literal["auto", "single", "coarse_to_fine"] = "single"
    """Network: single (the paper: one sweep at the input size), coarse_to_fine (the sweep on
    the views halved, then a narrow pass at the input size; ``coarse_to_fine``), or auto:
    coarse_to_fine for views whose longest side is at least 2 x coarse_to_fine.coarse_size_px.
    single stays the default until the narrow pass matches its accuracy (README, "Coarse to
    fine": 2.8x faster at 768x576, within 0.25% 0.009 lower)."""
    coarse_to_fine: CoarseToFineSection = field(default_factory=lambda: CoarseToFineSection())
    """How the two passes are sized."""
    narrow_checkpoint: str | None = None
    """Weights of the narrow pass; None = the shipped model/weights/d2hc_aerial_narrow.pt."""

    def __post_init__(self) -> None:
        if self.num_source_views < 1:
            raise ValueError(f"model.num_source_views must be >= 1, got {self.num_source_views}")
        if self.prob_radius < 0:
            raise ValueError(f"model.prob_radius must be >= 0, got {self.prob_radius}")
        if self.refinement not in REFINEMENTS:
            raise ValueError(f"model.refinement must be one of {REFINEMENTS}, got "
                             f"{self.refinement!r}")
        if self.refinement == "local_mean" and self.prob_radius < 1:
            raise ValueError("model.refinement = local_mean needs model.prob_radius >= 1 (the "
                             "hypotheses on each side of the winner it averages)")


@dataclass(frozen=True)
class FilterSection(FilterConfig):
    """Consistency filtering of each view against its neighbours (the filter stage).

    Every field of ``fusion.consistency.FilterConfig`` (check, prob_thresh, dynamic_lambda,
    dynamic_tau, ...) plus which neighbours' maps the stage reads and how it prepares them.
    """

    # Calibrated for aerial blocks on held-out surveys (bench/filter_sweep.py): lambda from the
    # hypothesis spacing and tau per visible neighbour; configs/filter_paper.yaml has the paper's.
    dynamic_tau: float = 0.45
    """Keep a pixel when C_geo = sum_j c_ij reaches this (tau; with in_frame: scaled by the
    share of neighbours whose image the point lies in)."""
    dynamic_tau_scaling: Literal["none", "in_frame"] = "in_frame"
    """none: keep when C_geo >= tau (the paper). in_frame: a pixel inside the images of only m
    of the N neighbours checked needs tau * max(m, 1) / N."""
    num_neighbors: int = 10
    """Neighbours (best-ranked first in the pair list) each view is checked against."""
    mask_sources_by_prob: bool = True
    """Blank the neighbours' pixels whose probability is below prob_thresh before checking."""
    dynamic_depth_steps: float | None = 4.0
    """When set, lambda is per view instead of dynamic_lambda: a relative depth error of this
    many depth-hypothesis steps (at the view's median depth, with the D the view was inferred
    with) costs as much as one pixel of reprojection error. Carries across depth ranges, D and
    image sizes, where one lambda does not."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_neighbors < 1:
            raise ValueError(f"filter.num_neighbors must be >= 1, got {self.num_neighbors}")
        if self.dynamic_depth_steps is not None and not self.dynamic_depth_steps > 0:
            raise ValueError(f"filter.dynamic_depth_steps must be > 0, got "
                             f"{self.dynamic_depth_steps}")


@dataclass(frozen=True)
class GroundSection:
    """The ground frame tiles live in (its up axis comes from the cameras)."""

    up_method: UpMethod = "auto"
    """auto (plane through the camera centres), view_direction or image_up (tiling.ground)."""


@dataclass(frozen=True)
class TileSection:
    """How the ground plane is cut into tiles (the tile stage)."""

    target_points_per_tile: int = 2_000_000
    """Tile side chosen so a tile's core holds about this many points (bounds fuse memory)."""
    tile_size_m: float | None = None
    """Tile side in scene units; when set it replaces target_points_per_tile."""
    halo_m: float = 0.0
    """Views whose points come within this distance of a tile's core are read by that tile."""

    def __post_init__(self) -> None:
        self.tiling()  # validates

    def tiling(self) -> TilingConfig:
        """The ``tiling.TilingConfig`` this section describes."""
        if self.tile_size_m is not None:
            return TilingConfig(tile_size_m=self.tile_size_m, halo_m=self.halo_m)
        return TilingConfig(target_points_per_tile=self.target_points_per_tile, halo_m=self.halo_m)


@dataclass(frozen=True)
class FuseSection:
    """What each tile's point cloud holds (the fuse stage)."""

    voxel_size_m: float | None = None
    """Average the points in cubes of this side (a grid fixed in the ground frame, so tiles
    never split a voxel); None keeps every point."""
    colors: bool = True
    """Per-point RGB from the view's image."""
    normals: bool = False
    """Per-point normals from the fused depth map."""
    confidences: bool = True
    """Per-point c_geo (float) and num_consistent (int) attributes."""

    def __post_init__(self) -> None:
        if self.voxel_size_m is not None and not self.voxel_size_m > 0:
            raise ValueError(f"fuse.voxel_size_m must be > 0 or null, got {self.voxel_size_m}")


CloudFormat = Literal["ply", "laz", "las"]


@dataclass(frozen=True)
class MergeSection:
    """The merged cloud (the merge stage)."""

    file_name: str = "merged.ply"
    """Name of the merged PLY inside the output folder (the LAS/LAZ cloud takes its stem)."""
    formats: tuple[CloudFormat, ...] = ("ply", "laz")
    """Merged clouds to write: ply (scene coordinates, doubles), laz / las (LAS 1.4, point
    format 7, in the products' frame: the CRS or the local ground frame, Z up)."""

    def __post_init__(self) -> None:
        if "/" in self.file_name or not self.file_name.endswith(".ply"):
            raise ValueError(f"merge.file_name must be a plain file name ending in .ply, "
                             f"got {self.file_name!r}")
        if not self.formats or len(set(self.formats)) != len(self.formats):
            raise ValueError(f"merge.formats: expected one or more of ply, laz, las, each once; "
                             f"got {list(self.formats)}")

    def path(self, out, fmt: CloudFormat) -> Path:
        """The merged cloud of format ``fmt`` in run folder ``out`` (LAS / LAZ take the PLY's
        stem)."""
        return (Path(out) / self.file_name).with_suffix(f".{fmt}")

    def paths(self, out) -> dict[str, Path]:
        """Format -> the merged cloud's path in run folder ``out``: the formats asked for, and
        the PLY always (the others are converted from it)."""
        return {f: self.path(out, f) for f in ("ply", *self.formats)}


@dataclass(frozen=True)
class DsmSection:
    """The digital surface model (the dsm stage): a raster of the fused points' top surface."""

    enabled: bool = True
    """Write ``OUT/dsm.tif`` (and the orthophoto, which lies on its grid)."""
    cell_m: float | None = None
    """Cell side in metres (scene units); None = gsd_multiple x the views' median ground
    sample distance. Tile edges are put on cell edges, so it is an input of the tile plan."""
    gsd_multiple: float = 2.0
    """Cell side in ground sample distances when cell_m is None."""
    percentile: float = 90.0
    """A cell's height: this percentile of the heights of the fused points in it (a robust
    top surface)."""
    fill_max_cells: int = 64
    """Holes of at most this many cells are filled by interpolation; larger ones stay nodata."""

    def __post_init__(self) -> None:
        if self.cell_m is not None and not self.cell_m > 0:
            raise ValueError(f"dsm.cell_m must be > 0 or null, got {self.cell_m}")
        if not self.gsd_multiple > 0:
            raise ValueError(f"dsm.gsd_multiple must be > 0, got {self.gsd_multiple}")
        if not 0 <= self.percentile <= 100:
            raise ValueError(f"dsm.percentile must be in [0, 100], got {self.percentile}")
        if self.fill_max_cells < 0:
            raise ValueError(f"dsm.fill_max_cells must be >= 0, got {self.fill_max_cells}")


@dataclass(frozen=True)
class OrthoSection(OrthoConfig):
    """The orthophoto (the ortho stage), on the DSM's grid: every field of
    ``fusion.ortho.OrthoConfig`` (visibility, view weights, blending, exposure) and whether to
    make it."""

    enabled: bool = True
    """Write ``OUT/ortho.tif`` (needs the DSM)."""

    @classmethod
    def _field_prefix(cls) -> str:
        return "ortho."


TLS_FIELDS = ("tls_ca_file", "tls_cert_file", "tls_key_file")


@dataclass(frozen=True)
class ClusterSection:
    """Where and how the tasks run; never changes a result, so never fingerprinted."""

    scheduler_address: str | None = None
    """Connect to this Dask scheduler (tcp://host:8786); None = start a LocalCluster;
    "synchronous" = run every task in this process, one after another (debugging)."""
    connect_timeout_s: float = 10.0
    """How long to wait for the scheduler at ``scheduler_address`` before giving up."""
    tls_ca_file: str | None = None
    """A ``tls://`` scheduler: PEM file of the CA that signed the scheduler's certificate."""
    tls_cert_file: str | None = None
    """A ``tls://`` scheduler: this client's PEM certificate (Dask's TLS is mutual)."""
    tls_key_file: str | None = None
    """A ``tls://`` scheduler: the private key of ``tls_cert_file`` (PEM)."""
    n_workers: int = 0
    """LocalCluster worker processes; 0 = sized to the machine (cores, and memory / 3 GB)."""
    threads_per_worker: int = 1
    """Tasks a LocalCluster worker runs at once."""
    adapt_min: int | None = None
    """With adapt_max: let the LocalCluster grow and shrink between these worker counts."""
    adapt_max: int | None = None
    """Upper worker count of adaptive scaling."""
    memory_limit: str = "auto"
    """Memory limit per LocalCluster worker (Dask syntax: "auto", "4GB", ...)."""
    host: str = "127.0.0.1"
    """Interface the LocalCluster's scheduler and workers listen on (another host's address or
    "0.0.0.0" opens them to the network)."""
    dashboard_address: str | None = "127.0.0.1:8787"
    """Where the LocalCluster serves its dashboard (a bare ":PORT" binds ``host``, ":0" any free
    port there; "0.0.0.0:8787" opens it to the network); None = no dashboard."""
    use_gpu: bool = False
    """Inference tasks ask for the Dask resource GPU=1 (workers started with --resources GPU=1)."""
    infer_views_per_task: int | Literal["auto"] = "auto"
    """Views per infer task (a worker reads a task's next view while it infers the current
    one); auto: tasks of about ``task_target_s`` by the start-up estimate of a view's time, at
    least 2 views, at most 64 and few enough for 4 tasks per task slot
    (``pipeline.task_sizing``)."""
    filter_views_per_task: int | Literal["auto"] = "auto"
    """Views per filter task; auto: as for infer, by the filter's time per view at this size
    and ``filter.num_neighbors``, at least 4."""
    task_target_s: float = 2.0
    """About how long an auto-sized task lasts: a Dask task costs the scheduler and the driver
    milliseconds of CPU, a share of the run that grows as tasks shrink."""
    fuse_tiles_per_task: int = 4
    """Tiles per fuse task (neighbours in the plan): a task reads and back-projects each of
    its tiles' views once, however many of its tiles the view feeds."""
    task_retries: int = 1
    """Dask retries of a task that raised (per-view errors are recorded, not raised)."""
    verify_on_resume: bool = True
    """When resuming, check the chunks of views marked done and redo damaged ones."""
    verify_read_back: Literal["recent", "all"] = "recent"
    """What a resume's check reads back: recent (every done view's chunks are found in one
    listing and must be non-empty; only the views marked done within ``verify_recent_s`` of
    the run's last marker, the only ones a machine crash can have left unwritten, are read
    and checksummed) or all (every done view is read back: after a disk fault)."""
    verify_recent_s: float | Literal["auto"] = "auto"
    """The window of ``verify_read_back: recent``, seconds before the run's last done marker;
    auto: what a crash can have cost the run folder (``pipeline.writeback``): 0 where this
    host has not restarted since the last marker (a killed process loses nothing it wrote) or
    on object storage, the kernel's writeback delay + 30 s where it has, 120 s on a network
    file system."""
    mosaic_memory_mb: int = 512
    """Memory (MB) a dsm or ortho mosaic task works in: it writes the rasters window by window
    within it, however large they are (plus one decoded tile block)."""

    def __post_init__(self) -> None:
        for name in ("n_workers", "task_retries"):
            if getattr(self, name) < 0:
                raise ValueError(f"cluster.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("threads_per_worker", "fuse_tiles_per_task"):
            if getattr(self, name) < 1:
                raise ValueError(f"cluster.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("infer_views_per_task", "filter_views_per_task"):
            value = getattr(self, name)
            if value != "auto" and not (isinstance(value, int) and value >= 1):
                raise ValueError(f"cluster.{name} must be auto or an integer >= 1, got "
                                 f"{value!r}")
        if not self.task_target_s > 0:
            raise ValueError(f"cluster.task_target_s must be > 0, got {self.task_target_s}")
        if self.verify_read_back not in ("recent", "all"):
            raise ValueError(f"cluster.verify_read_back must be recent or all, got "
                             f"{self.verify_read_back!r}")
        if self.verify_recent_s != "auto" and not (
                isinstance(self.verify_recent_s, (int, float)) and self.verify_recent_s >= 0):
            raise ValueError(f"cluster.verify_recent_s must be auto or seconds >= 0, got "
                             f"{self.verify_recent_s!r}")
        if self.mosaic_memory_mb < 16:
            raise ValueError(f"cluster.mosaic_memory_mb must be >= 16, got {self.mosaic_memory_mb}")
        if (self.adapt_min is None) != (self.adapt_max is None):
            raise ValueError("cluster.adapt_min and cluster.adapt_max go together "
                             f"(got {self.adapt_min!r} and {self.adapt_max!r})")
        if not self.connect_timeout_s > 0:
            raise ValueError(f"cluster.connect_timeout_s must be > 0, got {self.connect_timeout_s}")
        tls = {name: getattr(self, name) for name in TLS_FIELDS}
        if (self.scheduler_address or "").startswith("tls://"):
            missing = [name for name, value in tls.items() if not value]
            if missing:
                raise ValueError(f"--scheduler {self.scheduler_address} needs cluster."
                                 f"{', cluster.'.join(missing)} (PEM files: the CA, this client's "
                                 "certificate and its key)")
        elif any(tls.values()):
            raise ValueError(f"cluster.{next(n for n, v in tls.items() if v)} is set but the "
                             f"scheduler address is {self.scheduler_address!r}; expected a "
                             "tls://HOST:PORT address")
        if self.adapt_min is not None and not 0 <= self.adapt_min <= self.adapt_max:
            raise ValueError(f"cluster: need 0 <= adapt_min <= adapt_max, got "
                             f"{self.adapt_min}:{self.adapt_max}")


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs, one section per concern."""

    scene: SceneSection = field(default_factory=SceneSection)
    model: ModelSection = field(default_factory=ModelSection)
    filter: FilterSection = field(default_factory=FilterSection)
    ground: GroundSection = field(default_factory=GroundSection)
    tile: TileSection = field(default_factory=TileSection)
    fuse: FuseSection = field(default_factory=FuseSection)
    merge: MergeSection = field(default_factory=MergeSection)
    dsm: DsmSection = field(default_factory=DsmSection)
    ortho: OrthoSection = field(default_factory=OrthoSection)
    cluster: ClusterSection = field(default_factory=ClusterSection)


def stage_config(config: RunConfig, stage) -> dict:
    """The part of ``config`` that the fingerprint of ``stage`` (a ``pipeline.stages.spec.Stage``)
    covers: its ``config_sections`` less its ``config_skipped`` fields, and its
    ``config_fields`` of other sections. The plane sweep's settings count only when it is the
    estimator."""
    from configs.loader import to_dict

    out = {}
    for section in stage.config_sections:
        values = to_dict(getattr(config, section))
        for skipped in stage.config_skipped.get(section, ()):
            values.pop(skipped)
        if section == "model" and config.model.estimator != "planesweep":
            values.pop("planesweep")   # settings of an estimator that does not run
        out[section] = values
    for section, names in stage.config_fields.items():
        values = to_dict(getattr(config, section))
        out[f"{section}:{','.join(names)}"] = {n: values[n] for n in names}
    return out


def config_yaml(config: RunConfig) -> str:
    """The resolved config as YAML (what ``OUT/config.yaml`` holds; loads back unchanged)."""
    from configs.loader import to_dict
    import yaml

    return yaml.safe_dump(to_dict(config), sort_keys=False)


def load_run_config(path: str | None = None, overrides: list[str] | None = None) -> RunConfig:
    """Defaults, then the YAML file ``path`` (partial is fine), then ``key=value`` overrides."""
    from configs.loader import apply_overrides, build_dataclass, to_dict
    import yaml

    config = RunConfig()
    if path:
        with open(path) as f:
            data = yaml.safe_load(f) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: top level must be a mapping of config sections")
        merged = to_dict(config)
        for section, values in data.items():
            if section not in merged:
                raise ValueError(f"{path}: unknown config section {section!r} "
                                 f"(known: {', '.join(merged)})")
            if not isinstance(values, dict):
                raise ValueError(f"{path}: section {section!r} must be a mapping")
            _deep_update(merged[section], values, f"{path}:{section}")
        config = build_dataclass(RunConfig, merged, where=str(path))
    return apply_overrides(config, overrides or [])


def replace_section(config: RunConfig, section: str, **changes) -> RunConfig:
    """A copy of ``config`` with fields of one section replaced."""
    return dataclasses.replace(config, **{section: dataclasses.replace(getattr(config, section),
                                                                       **changes)})


def _deep_update(target: dict, values: dict, where: str) -> None:
    for key, value in values.items():
        if key not in target:
            raise ValueError(f"{where}: unknown key {key!r} (known: {', '.join(target)})")
        if isinstance(target[key], dict) and isinstance(value, dict):
            _deep_update(target[key], value, f"{where}.{key}")
        else:
            target[key] = value
