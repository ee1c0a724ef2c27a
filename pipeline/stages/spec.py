"""What a stage declares, and the registry that orders the stages into a graph.

A ``Stage`` is one module's declaration (``pipeline.stages.<name>``): its name and what its
keys are (view indices, tile ids, or one key for the whole run), the config it is
fingerprinted by, the stages it reads (``upstream``), its outputs (per-view arrays in the run
store, files in the run folder) and its hooks: ``plan`` (the tasks still to do, driver side),
``task`` (what one task does, worker side) and ``verify`` (on a resume, drop the keys whose
outputs are missing or damaged).

Invalidation follows the graph (``Registry.downstream``): a changed fingerprint or
``--restart-from X`` clears X and every stage that reads X, directly or through others; and a
stage that computes keys in a run clears the stages downstream of it first. One exception, on
edges between two stages keyed by view: their dependency is per view (a filter marker records
which neighbours had no depth), so computing some views of the upper stage leaves the lower
one's other views alone (``Registry.stale_after``).

This module is a leaf: the run store, ``d2hc status`` and the report read a ``Registry`` they
are handed, and import no stage module (``pipeline.stages.registry`` lists those).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

KeyKind = Literal["view", "tile", "run"]
OutputRole = Literal["product", "aux", "work"]


@dataclass(frozen=True)
class ArraySpec:
    """A per-view array of the run store: shape (V, H, W) when ``item_shape`` is None, else
    (V, *item_shape); one chunk per view."""

    name: str
    stage: str
    dtype: str
    item_shape: tuple[int, ...] | None
    fill_value: float | int | bool


@dataclass(frozen=True)
class Output:
    """A file (or folder) a stage writes in the run folder.

    ``role``: product (what a user opens: listed by the run's summary and the report), aux
    (previews, coverage: listed by the report), work (the run's own intermediate files).
    """

    path: Path
    what: str
    role: OutputRole = "work"
    counted: bool = False
    """A cloud whose point count is the ``num_points`` of its stage's "run" done marker."""


def _no_tasks(run) -> list:
    return []


def _no_outputs(out: Path, config: dict) -> list[Output]:
    return []


@dataclass(frozen=True, eq=False)
class Stage:
    """One stage of the run (the module docstring says how the fields are used).

    Hooks: ``plan(run: PlanContext) -> list[Task]`` the tasks still to do (empty: nothing to
    do, or not ready: its upstream is not complete); ``task(ctx, ...) -> TaskReport`` the
    worker function of its per-key tasks (a stage may have more, named by its plan: the
    dsm's mosaic); ``verify(run: PlanContext) -> list[Task]`` on a resume,
    forget (``store.forget``) keys whose outputs are missing or damaged, or return tasks that
    read them back; ``outputs(out, config) -> list[Output]`` the files it writes for the
    resolved ``config`` (a dict, ``RunStore.config``); ``count_keys(num_views, tile_plan,
    config) -> int | None`` its keys when complete (None: unknown before the tile stage).
    """

    name: str
    keyed_by: KeyKind
    """view: view indices; tile: tile ids (and names of whole-scene keys: the dsm's "mosaic");
    run: "run"."""
    upstream: tuple[str, ...] | Literal["all"]
    """The stages whose results this one reads or waits for ("all": every earlier stage)."""
    plan: Callable
    task: Callable
    verify: Callable = _no_tasks
    inputs: tuple[str, ...] = ()
    """Fingerprints besides its config's: "scene" (cameras, sizes, pairs), "checkpoint"."""
    config_sections: tuple[str, ...] = ()
    """Config sections its fingerprint ``config/<name>`` covers (whole)."""
    config_fields: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    """Fields of other sections its fingerprint also covers (section -> field names)."""
    config_skipped: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    """Fields of its sections that say how it runs, not what it computes: not fingerprinted."""
    arrays: tuple[ArraySpec, ...] = ()
    outputs: Callable[[Path, dict], list[Output]] = _no_outputs
    count_keys: Callable | None = None
    reads_outcome: bool = False
    """It describes the finished run (the report): the driver records the run's outcome in
    ``OUT/run.json`` before planning it."""

    @property
    def config_fingerprint(self) -> str | None:
        """The name of its config's fingerprint ("config/<name>"), None when it has none."""
        return f"config/{self.name}" if self.config_sections or self.config_fields else None

    @property
    def fingerprints(self) -> tuple[str, ...]:
        """The names of every fingerprint it depends on directly."""
        own = self.config_fingerprint
        return self.inputs + ((own,) if own else ())

    def total(self, num_views: int, tile_plan, config: dict) -> int | None:
        """Keys when complete: ``count_keys`` when given, else by ``keyed_by`` (a tile-keyed
        stage: one per tile of ``tile_plan``, None before there is one)."""
        if self.count_keys is not None:
            return self.count_keys(num_views, tile_plan, config)
        if self.keyed_by == "view":
            return num_views
        if self.keyed_by == "run":
            return 1
        return None if tile_plan is None else len(tile_plan.tiles)


class Registry:
    """The stages in run order (each after its upstream); a graph of upstream edges.

    ``register(stage, before=...)`` adds one (a new product: one module and this call).
    """

    def __init__(self, stages: Iterable[Stage] = ()):
        self._stages: list[Stage] = []
        for stage in stages:
            self.register(stage)

    # --- building -------------------------------------------------------------------------
    def register(self, stage: Stage, before: str | None = None) -> Stage:
        """Add ``stage`` at the end, or just before the stage ``before``; returns it.
        ValueError for a name taken, an unknown upstream stage or one that would come after."""
        if stage.name in self.names:
            raise ValueError(f"stage {stage.name!r} is registered already")
        at = len(self._stages) if before is None else self.index(before)
        earlier = {s.name for s in self._stages[:at]}
        if stage.upstream != "all":
            unknown = [u for u in stage.upstream if u not in earlier]
            if unknown:
                raise ValueError(f"stage {stage.name!r}: upstream {unknown} must be registered "
                                 f"before it (stages before it: {sorted(earlier) or 'none'})")
        for array in stage.arrays:
            if array.stage != stage.name:
                raise ValueError(f"stage {stage.name!r}: array {array.name!r} says stage "
                                 f"{array.stage!r}")
        self._stages.insert(at, stage)
        return stage

    def unregister(self, name: str) -> None:
        """Remove stage ``name``; ValueError when another stage names it upstream."""
        readers = [s.name for s in self._stages if s.upstream != "all" and name in s.upstream]
        if readers:
            raise ValueError(f"stage {name!r} is upstream of {readers}")
        self._stages.remove(self[name])

    # --- reading --------------------------------------------------------------------------
    def __iter__(self) -> Iterator[Stage]:
        return iter(tuple(self._stages))

    def __len__(self) -> int:
        return len(self._stages)

    def __getitem__(self, name: str) -> Stage:
        for stage in self._stages:
            if stage.name == name:
                return stage
        raise ValueError(f"unknown stage {name!r}; stages are {', '.join(self.names)}")

    def __contains__(self, name: object) -> bool:
        return name in self.names

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self._stages)

    def index(self, name: str) -> int:
        return self.names.index(self[name].name)

    def upstream(self, name: str) -> tuple[str, ...]:
        """The stages ``name`` reads directly, in run order."""
        stage = self[name]
        if stage.upstream == "all":
            return self.names[:self.index(name)]
        return tuple(n for n in self.names if n in stage.upstream)

    def downstream(self, name: str) -> tuple[str, ...]:
        """``name`` and every stage that reads it, directly or through others, in run order:
        what a changed fingerprint of ``name`` or ``--restart-from name`` clears."""
        return self._closure(name, per_view=False)

    def stale_after(self, name: str) -> tuple[str, ...]:
        """The stages to clear before ``name`` computes keys in a run: those downstream of it,
        less those reached only over view-to-view edges (their dependency is per view), in
        run order; not ``name`` itself."""
        return tuple(n for n in self._closure(name, per_view=True) if n != name)

    def _closure(self, name: str, per_view: bool) -> tuple[str, ...]:
        reached = {self[name].name}
        for stage in self._stages[self.index(name) + 1:]:
            for up in self.upstream(stage.name):
                keyed = per_view and stage.keyed_by == "view" and self[up].keyed_by == "view"
                if up in reached and not keyed:
                    reached.add(stage.name)
                    break
        return tuple(n for n in self.names if n in reached)

    @property
    def arrays(self) -> tuple[ArraySpec, ...]:
        """Every stage's per-view arrays, in run order."""
        return tuple(a for s in self._stages for a in s.arrays)

    @property
    def fingerprint_names(self) -> tuple[str, ...]:
        """Every fingerprint any stage depends on, in run order."""
        return tuple(n for s in self._stages for n in s.fingerprints)

    def outputs(self, out: str | Path, config: dict,
                roles: Sequence[OutputRole] = ("product",)) -> list[Output]:
        """The outputs of every stage with one of ``roles`` for ``config``, in run order."""
        return [o for s in self._stages for o in s.outputs(Path(out), config) if o.role in roles]
