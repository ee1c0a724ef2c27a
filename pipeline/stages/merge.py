"""The merge stage: one task streams the tile PLYs into ``OUT/<merge.file_name>`` in the order
of their merge keys (view, then pixel: the same bytes however the scene was cut into tiles),
then the LAS / LAZ clouds of ``merge.formats`` from it, in the products' frame.

Key: "run"; it waits for every tile of the plan to be fused. Fingerprint ``config/merge``. On
a resume a merged cloud that is missing or holds another count than the marker is merged
again.
"""

from __future__ import annotations

import contextlib
import logging
import time

import numpy as np

from fusion.tile_cloud import TileCloud
from pipeline.disk import is_disk_error
from pipeline.run_folder import tile_keys_name, tile_name
from pipeline.run_location import run_location
from pipeline.stages.fuse import ply_cloud
from pipeline.stages.records import PlanContext, RunContext, Task, TaskReport, task_key
from pipeline.stages.spec import Output, Stage
from pipeline.stages.worker import task_report

log = logging.getLogger("pipeline.stages")


def plan(run: PlanContext) -> list[Task]:
    """The merge task once every tile of the plan is fused and the merge is not done."""
    tile_plan, store = run.tile_plan, run.store
    if (tile_plan is None or store.is_done("merge", "run")
            or not all(store.is_done("fuse", t.id) for t in tile_plan.tiles)):
        return []
    return [Task(task_key("merge", "run", run.token), "merge", ("run",), task,
                 (run.ctx, tuple(t.id for t in tile_plan.tiles)))]


def task(ctx: RunContext, tile_ids: tuple[str, ...], *after) -> TaskReport:
    """Merge the tile PLYs into ``OUT/<merge.file_name>`` (atomically) in the order of their
    merge keys, then the LAS/LAZ clouds of ``merge.formats``; the PLY is removed when
    ``merge.formats`` does not ask for it."""
    from pipeline.io.las import ply_to_las
    from pipeline.io.ply import write_ply
    from pipeline.io.ply_merge import merge_ply_files

    started, clock = time.time(), time.perf_counter()
    store = ctx.store()
    if store.is_done("merge", "run"):
        return task_report("merge", "merge", started, clock, skipped=("run",))
    merge, location = ctx.config.merge, run_location(ctx.out)
    names = {fmt: path.name for fmt, path in merge.paths("").items()}
    try:
        # the tiles are read from local copies and the clouds written to local files, which
        # are uploaded as one object each at the end of the block (local folder: in place)
        with contextlib.ExitStack() as files:
            paths = {fmt: files.enter_context(location.writing(name))
                     for fmt, name in names.items()}
            if tile_ids:
                keys = [np.load(files.enter_context(location.reading(tile_keys_name(t))),
                                mmap_mode="r") for t in tile_ids]
                tiles = [files.enter_context(location.reading(tile_name(t))) for t in tile_ids]
                total = merge_ply_files(tiles, paths["ply"], comment="d2hc merged cloud",
                                        keys=keys)
            else:  # no view kept a point
                fuse = ctx.config.fuse
                write_ply(paths["ply"], ply_cloud(ctx, TileCloud.empty(fuse.colors,
                                                                       fuse.normals)))
                total = 0
            products, bounds = ctx.products, _fused_bounds(store, tile_ids)
            for fmt, path in paths.items():
                if fmt != "ply":
                    ply_to_las(paths["ply"], path, to_product=products.from_file,
                               crs_wkt=products.crs_wkt, frame_json=products.frame_json(),
                               bounds=bounds)
            if "ply" not in merge.formats:
                paths["ply"].unlink()
        for fmt in {"ply", "laz", "las"} - set(merge.formats):     # of an earlier config
            location.remove(merge.path("", fmt).name)
        store.mark_done("merge", "run", {"num_points": total, "num_tiles": len(tile_ids),
                                         "files": {f: location.display(names[f])
                                                   for f in merge.formats}})
    except Exception as exc:
        if is_disk_error(exc):
            raise
        store.mark_failed("merge", "run", exc)
        return task_report("merge", "merge", started, clock, failed=("run",))
    return task_report("merge", "merge", started, clock, computed=("run",), num_points=total)


def _fused_bounds(store, tile_ids: tuple[str, ...]) -> tuple | None:
    """(product min (3,), max (3,), largest view) of the points of ``tile_ids``, from their
    fuse markers (``fuse.product_bounds``); None when a tile with points has none (fused by an
    older d2hc, or a non-finite coordinate) or no tile has points."""
    records = [store.done_record("fuse", t) or {} for t in tile_ids]
    records = [r for r in records if r.get("num_points", 1) > 0]
    if not records or any("product_min" not in r for r in records):
        return None
    return (np.min([r["product_min"] for r in records], axis=0),
            np.max([r["product_max"] for r in records], axis=0),
            max(int(r["max_view"]) for r in records))


def _merge_section(config: dict):
    from configs.loader import build_dataclass
    from pipeline.config import MergeSection

    return build_dataclass(MergeSection, config.get("merge") or {}, where="merge")


def verify(run: PlanContext) -> list[Task]:
    """Forget the merge when one of its clouds is missing or holds another count."""
    from pipeline.io.las import read_las_point_count
    from pipeline.io.ply_merge import read_ply_header

    store = run.store
    if not store.is_done("merge", "run"):
        return []
    merge, location = run.ctx.config.merge, run_location(run.ctx.out)
    count = (store.done_record("merge", "run") or {}).get("num_points")
    for name in (merge.path("", fmt).name for fmt in merge.formats):
        try:
            with location.reading(name) as path:
                found = (read_ply_header(path).count if path.suffix == ".ply"
                         else read_las_point_count(path))
        except (OSError, ValueError):
            found = None
        if found != count:
            log.warning("%s is missing or damaged; it is merged again", location.display(name))
            store.forget("merge", "run")
            break
    return []


def _outputs(out, config: dict) -> list[Output]:
    """The merged clouds (named after ``merge.file_name``): those of ``merge.formats`` are
    products; the PLY they are converted from is always listed (the report shows it absent
    when ``merge.formats`` leaves it out)."""
    merge = _merge_section(config)
    return [Output(path, f"point cloud ({fmt.upper()})",
                   "product" if fmt in merge.formats else "aux", counted=True)
            for fmt, path in merge.paths(out).items()]


STAGE = Stage(name="merge", keyed_by="run", upstream=("fuse",), plan=plan, task=task,
              verify=verify, config_sections=("merge",), outputs=_outputs)
