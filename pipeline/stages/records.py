"""The records planning and execution pass around: ``RunContext`` (what a task needs to find its
inputs), ``Task`` (one unit of work), ``TaskReport`` (what a task did) and ``PlanContext``
(what a stage's ``plan`` and ``verify`` see, driver side). A module of its own, so that the
stage modules and the driver both import it and not each other.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from pipeline.config import RunConfig
from pipeline.run_folder import TilePlan, read_tile_plan
from pipeline.stages.spec import Registry
from pipeline.store import RunStore
from tiling.product_frame import ProductFrame


@dataclass(frozen=True)
class RunContext:
    """What every task needs to find its inputs; small, pickled into each task.

    Fields: ``out`` run folder; ``scene_path`` and ``work_dir`` as given to ``read_scene``;
    ``scene_fingerprint`` and ``checkpoint_fingerprint`` (workers check they read the same
    scene, and key their model cache on the weights); ``ground_frame`` the
    ``tiling.GroundFrame`` as a dict; ``product_frame`` the ``tiling.ProductFrame`` of the
    products (CRS or local, and the scene's world offset) as a dict; ``config`` the resolved
    run config; ``registry`` the run's stages.
    """

    out: str
    scene_path: str
    work_dir: str
    scene_fingerprint: str
    checkpoint_fingerprint: str
    ground_frame: dict
    product_frame: dict
    config: RunConfig
    registry: Registry

    @property
    def products(self) -> ProductFrame:
        """``product_frame`` as the ``tiling.ProductFrame`` it describes."""
        return ProductFrame.from_dict(self.product_frame)

    def store(self) -> RunStore:
        """The run's store (a cheap handle; each task opens its own)."""
        return RunStore(self.out, self.registry)


@dataclass(frozen=True)
class TaskReport:
    """What a task did; returned by every stage function (small: it travels to the driver).

    ``computed``, ``skipped`` (already done when the task ran) and ``failed`` hold store keys
    (view indices, tile ids, "run"). ``seconds`` is the time spent inside the task, ``started``
    its start (worker clock, epoch seconds), ``worker`` "host:pid", ``peak_rss_mb`` the peak
    resident memory of the worker process so far, ``model_loads`` how many estimators that
    process has built, ``num_points`` the points the task wrote (filter, fuse, merge).
    ``filtered`` (filter): per computed view ``(view, u0, v0, u1, v1, num_points,
    median_depth)``, the ground bounds and point count it wrote to the store and its marker's
    median depth (NaN for none), so that the tile plan of the same run reads none of them
    (``PlanContext.filtered``); not logged to ``tasks.jsonl``.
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
    filtered: tuple = ()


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


@dataclass(eq=False)
class PlanContext:
    """What a stage's ``plan`` and ``verify`` hooks see (driver side): the run's store, scene
    and task context, a fresh task-key ``token`` per graph, whether a stage has computed a key
    in this run so far (``computed_anything``, read by the report), and the tasks planned
    before it into the same graph (``batch``: a filter task waits for its views' infer), and
    what the filter tasks of this run reported of their views (``filtered``: the rows of their
    ``TaskReport.filtered``, in the order they finished)."""

    store: RunStore
    scene: object
    ctx: RunContext
    token: str = ""
    computed_anything: bool = False
    batch: list = field(default_factory=list)
    filtered: list = field(default_factory=list)
    _done_times: dict = field(default_factory=dict, repr=False)

    def done_times(self, stage: str) -> dict:
        """``RunStore.done_times(stage)``, listed once for this context (the resume check of
        each view stage asks for every stage's markers)."""
        if stage not in self._done_times:
            self._done_times[stage] = self.store.done_times(stage)
        return self._done_times[stage]

    @property
    def tile_plan(self) -> TilePlan | None:
        """The tile plan (``OUT/tiles.json``) when the tile stage is done, else None."""
        return read_tile_plan(self.ctx.out) if self.store.is_done("tile", "run") else None


def run_token() -> str:
    """A short random suffix that keeps this run's task keys apart from other runs' on a
    shared scheduler."""
    return uuid.uuid4().hex[:8]


def task_key(stage: str, first, token: str) -> str:
    """The Dask key of a task of ``stage`` whose first item is ``first``."""
    label = f"{first:06d}" if isinstance(first, int) else str(first)
    return f"{stage}-{label}-{token}"


def batches(items: Sequence, size: int) -> list[tuple]:
    """``items`` sorted, in consecutive groups of ``size``."""
    items = sorted(items)
    return [tuple(items[i:i + size]) for i in range(0, len(items), size)]
