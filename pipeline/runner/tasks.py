"""The records planning and execution pass around: ``RunContext`` (what a task needs to find its
inputs), ``Task`` (one unit of work) and ``TaskReport`` (what a task did). A module of its own,
so that the planner and the stage functions both import it and not each other."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from pipeline.config import RunConfig
from tiling.product_frame import ProductFrame


@dataclass(frozen=True)
class RunContext:
    """What every task needs to find its inputs; small, pickled into each task.

    Fields: ``out`` run folder; ``scene_path`` and ``work_dir`` as given to ``read_scene``;
    ``scene_fingerprint`` and ``checkpoint_fingerprint`` (workers check they read the same
    scene, and key their model cache on the weights); ``ground_frame`` the
    ``tiling.GroundFrame`` as a dict; ``product_frame`` the ``tiling.ProductFrame`` of the
    products (CRS or local, and the scene's world offset) as a dict; ``config`` the resolved
    run config.
    """

    out: str
    scene_path: str
    work_dir: str
    scene_fingerprint: str
    checkpoint_fingerprint: str
    ground_frame: dict
    product_frame: dict
    config: RunConfig

    @property
    def products(self) -> ProductFrame:
        """``product_frame`` as the ``tiling.ProductFrame`` it describes."""
        return ProductFrame.from_dict(self.product_frame)


@dataclass(frozen=True)
class TaskReport:
    """What a task did; returned by every stage function (small: it travels to the driver).

    ``computed``, ``skipped`` (already done when the task ran) and ``failed`` hold store keys
    (view indices, tile ids, "run"). ``seconds`` is the time spent inside the task, ``started``
    its start (worker clock, epoch seconds), ``worker`` "host:pid", ``peak_rss_mb`` the peak
    resident memory of the worker process so far, ``model_loads`` how many estimators that
    process has built, ``num_points`` the points the task wrote (filter, fuse, merge).
    """

    stage: str
    key: str
    computed: tuple = ()
    skipped: tuple = ()
    failed: tuple = ()
    seconds: float = 0.0
    started: float = 0.0
    worker: str = ""
    peak_rss_mb: float = 0.0
    model_loads: int = 0
    num_points: int = 0


@dataclass(frozen=True)
class Task:
    """One unit of work: ``func(*args, *reports of deps)`` produces ``items`` of ``stage``."""

    key: str
    stage: str
    items: tuple
    func: Callable
    args: tuple
    deps: tuple[str, ...] = ()
    resources: dict | None = field(default=None, compare=False)
    priority: int = 0
    """Among tasks ready to run, higher first (Dask's ``priority``)."""
