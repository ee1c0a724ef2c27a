"""The run store: per-view arrays in zarr 3, done markers and failure records, input fingerprints.

Layout of a run folder ``OUT``::

    OUT/store.zarr/                 zarr 3 group (attributes: shape, resolved config, fingerprints)
        depth, prob, ...            (V, H, W) arrays, one chunk per view; small per-view arrays
    OUT/done/<stage>/<key>.json     a key's done marker, written after all of its data
    OUT/failures/<stage>/<key>.json the error of a key whose last attempt failed

Safety across processes: zarr writes are safe when each task writes whole, distinct chunks, so
every per-view array is chunked one view per chunk, and every done marker and failure record
is its own small file (no shared status chunk whose read-modify-write could lose updates).
Files are written atomically (a temporary file renamed into place; zarr's local store does the
same for chunks). The order is: remove the key's done marker, write all of its chunks, write
the marker; a view whose chunks exist without a marker is redone. Chunks carry a crc32c
checksum, so a chunk damaged after the fact (a crash that lost buffered writes, a bad disk)
fails to read; ``is_done(..., verify=True)`` then drops the marker so the view is redone.

On object storage (``OUT`` an ``s3://`` URL: ``pipeline.run_location``) the same order holds
and each chunk, marker, failure record and metadata file is one object, written by one upload,
which is atomic (readers see the whole object or none; there is no rename), and read-after-
write consistent on S3 (a marker is seen by every reader once written; an S3-compatible store
must give the same). What differs: creating the store is not one rename, so it is complete
only once the group's attributes name the store format, written last; a store without them
is created again. Clearing a stage deletes its markers in batches, not all at once; the
driver clears with no worker running, and a clear interrupted half-way leaves fewer markers,
never a stale one, since the fingerprints are recorded after it.

Which stages and per-view arrays a store has, their keys and fingerprints, and what a
restart clears come from the stage registry it is opened with (``pipeline.stages``: this
module imports only its types). Workers open the store from its path (``RunStore`` pickles as
its path and registry); only the driver creates the store, changes its attributes or calls
``restart_from`` / ``clear``, with no worker running.
"""

from __future__ import annotations

import json
import os
import re
import socket
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import crc32c
import numpy as np
import zarr
from numcodecs import Zstd
from zarr.codecs import Crc32cCodec, ZstdCodec
from zarr.storage import WrapperStore

from pipeline.io.atomic import atomic_folder, temporary_name
from pipeline.run_location import RunLocation, run_location
from pipeline.stages.spec import ArraySpec, Registry

STORE_FORMAT = 1
ZARR_NAME = "store.zarr"
ZSTD_LEVEL = 3
"""The zstd level of every per-view array's chunks."""
_KEY = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


class IncompatibleStoreError(ValueError):
    """The existing store was made for another scene shape or with other inputs."""


class _MissingChunk(LookupError):
    """A chunk that is not in the store (raised by ``_StrictChunks``)."""


class _StrictChunks(WrapperStore):
    """A zarr store that raises ``_MissingChunk`` for a missing chunk instead of answering
    None (zarr then returns the fill value): on object storage this spares ``read`` a request
    asking whether the chunk exists before getting it."""

    async def get(self, key, prototype, byte_range=None):
        value = await self._store.get(key, prototype, byte_range)
        if value is None and not key.endswith("zarr.json"):
            raise _MissingChunk(key)
        return value


class CorruptChunkError(RuntimeError):
    """A view's chunk is missing or fails its checksum; ``reason`` is 'missing' or 'corrupt'."""

    def __init__(self, message: str, array: str, view: int, reason: Literal["missing", "corrupt"]):
        super().__init__(message)
        self.array, self.view, self.reason = array, view, reason


@dataclass(frozen=True)
class FailureRecord:
    """The last failed attempt at one key."""

    stage: str
    key: int | str
    label: str | None
    error: str
    traceback: str | None
    time_utc: str
    host: str
    pid: int


def _now_utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _write_json(location: RunLocation, name: str, data: dict) -> None:
    """Write ``data`` to ``name`` whole (a temporary file and a rename, or one upload)."""
    location.write_text(name, json.dumps(data, indent=1, sort_keys=True))


def _json_ready(config: dict, what: str) -> dict:
    def default(value):
        if isinstance(value, Path):
            return str(value)
        raise TypeError(f"{what}: {type(value).__name__} value {value!r} is not JSON-serialisable")
    if not isinstance(config, dict):
        raise TypeError(f"{what}: expected a dict, got {type(config).__name__}")
    return json.loads(json.dumps(config, default=default))


def _check_fingerprints(fingerprints: dict, registry: Registry) -> dict[str, str]:
    names = registry.fingerprint_names
    missing = [n for n in names if n not in fingerprints]
    unknown = [n for n in fingerprints if n not in names]
    if missing or unknown:
        raise ValueError(f"run store fingerprints: missing {missing}, unknown {unknown}; "
                         f"expected exactly {list(names)}")
    return {n: str(fingerprints[n]) for n in names}


def _file_size(path: Path) -> int:
    try:
        return os.stat(path).st_size
    except (FileNotFoundError, NotADirectoryError):
        return -1


def _checked_body(chunk: bytes) -> memoryview | None:
    """A chunk's compressed bytes when its trailing crc32c (4 bytes, little-endian: zarr's
    ``Crc32cCodec`` after zstd) matches them, else None."""
    body = memoryview(chunk)[:-4]
    if len(chunk) < 4 or crc32c.crc32c(body) != int.from_bytes(chunk[-4:], "little"):
        return None
    return body


class RunStore:
    """Handle on a run folder; cheap to create, pickles as its path and stage registry.

    ``registry``: the stages (``pipeline.stages.registry.REGISTRY``, or one with more): their
    order, keys, fingerprints and per-view arrays.
    """

    def __init__(self, path: str | Path, registry: Registry):
        self.location = run_location(path)
        self.path = self.location.folder   # a Path, or the URL of a folder on object storage
        self.registry = registry
        self._group = None
        self._arrays: dict = {}
        self._own: dict[str, bool] = {}   # _own_codecs, per array
        self._zstd = Zstd(level=ZSTD_LEVEL)   # the arrays' compressor (_create_arrays)

    def __getstate__(self) -> dict:
        return {"path": str(self.path), "registry": self.registry}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["path"], state["registry"])

    def _stage(self, name: str):
        return self.registry[name]

    def _stage_arrays(self, stage: str) -> tuple[ArraySpec, ...]:
        return tuple(a for a in self.registry.arrays if a.stage == stage)

    def __repr__(self) -> str:
        return f"RunStore({str(self.path)!r})"

    @property
    def zarr_path(self) -> Path | str:
        """The zarr group: a Path, or a URL on object storage."""
        if self.location.is_local:
            return self.path / ZARR_NAME
        return self.location.display(ZARR_NAME)

    def _exists(self) -> bool:
        """Whether the store was created (its group's metadata written)."""
        return self.location.exists(f"{ZARR_NAME}/zarr.json")

    # --- creation and opening -------------------------------------------------------------
    @classmethod
    def create_or_open(cls, path: str | Path, registry: Registry, num_views: int, height: int,
                       width: int, fingerprints: dict, config: dict,
                       restart_from: str | None = None) -> "RunStore":
        """Create the store, or open an existing one made for the same inputs (driver only).

        An existing store must have the same (V, H, W). When an input fingerprint changed,
        this raises ``IncompatibleStoreError`` naming the stages it invalidates, unless
        ``restart_from`` names a stage whose downstream (``Registry.downstream``) holds every
        stage the change invalidates: the markers of those stages are cleared and the new
        fingerprints recorded. ``restart_from`` also redoes stages whose inputs did not change.
        """
        fingerprints = _check_fingerprints(fingerprints, registry)
        config = _json_ready(config, "run store config")
        if restart_from is not None:
            registry[restart_from]
        store = cls(path, registry)
        if not store._complete():
            store._create(num_views, height, width, fingerprints, config)
            return store
        store._check_layout(num_views, height, width)
        store._adopt_new_stages(fingerprints)
        invalid = store.check_compatible(fingerprints)
        if restart_from is not None:
            store.restart_from(restart_from, fingerprints, config)
        elif invalid:
            raise IncompatibleStoreError(store._incompatibility_message(fingerprints, invalid))
        else:
            store._open_group().attrs.update({"config": config})
        return store

    @classmethod
    def open(cls, path: str | Path, registry: Registry) -> "RunStore":
        """Open an existing store (workers, ``d2hc status``); FileNotFoundError when there is none."""
        store = cls(path, registry)
        store._open_group()
        return store

    def _create(self, num_views, height, width, fingerprints, config) -> None:
        for name, n in (("num_views", num_views), ("height", height), ("width", width)):
            if int(n) != n or n < 1:
                raise ValueError(f"run store: {name} must be a positive integer, got {n!r}")
        for stale in ("done", "failures"):  # markers of a store that was deleted
            self.location.remove_folder(stale)
        attrs = {"d2hc_run_store": STORE_FORMAT, "num_views": int(num_views), "height": int(height),
                 "width": int(width), "config": config,
                 "stages": {s.name: {n: fingerprints[n] for n in s.fingerprints}
                            for s in self.registry}}
        if not self.location.is_local:   # no rename: the format attribute goes last
            self.location.remove_folder(ZARR_NAME)
            group = zarr.open_group(self.location.zarr_store(ZARR_NAME), mode="w", zarr_format=3,
                                    attributes={**attrs, "d2hc_run_store": None})
            self._create_arrays(group, num_views, height, width)
            group.attrs.update({"d2hc_run_store": STORE_FORMAT})
            return
        self.path.mkdir(parents=True, exist_ok=True)
        try:
            with atomic_folder(self.zarr_path, replace=False) as tmp:
                group = zarr.open_group(tmp, mode="w-", zarr_format=3, attributes=attrs)
                self._create_arrays(group, num_views, height, width)
        except FileExistsError:  # another driver created it first
            if not self._exists():
                raise

    def _create_arrays(self, group, num_views, height, width) -> None:
        for spec in self.registry.arrays:
            item = (int(height), int(width)) if spec.item_shape is None else spec.item_shape
            group.create_array(spec.name, shape=(int(num_views), *item), chunks=(1, *item),
                               dtype=spec.dtype, fill_value=spec.fill_value,
                               compressors=[ZstdCodec(level=ZSTD_LEVEL), Crc32cCodec()],
                               attributes={"stage": spec.stage})

    def _complete(self) -> bool:
        """Whether the store exists whole: locally its metadata (created by one rename), on
        object storage its metadata naming the store format (written last)."""
        if not self._exists():
            return False
        if self.location.is_local:
            return True
        data = json.loads(self.location.read_bytes(f"{ZARR_NAME}/zarr.json"))
        return data.get("attributes", {}).get("d2hc_run_store") is not None

    def _open_group(self):
        if self._group is None:
            if not self._exists():
                raise FileNotFoundError(f"no run store at {self.zarr_path}")
            store = self.location.zarr_store(ZARR_NAME)
            if not self.location.is_local:
                store = _StrictChunks(store)
            group = zarr.open_group(store, mode="r+", zarr_format=3)
            if group.attrs.get("d2hc_run_store") != STORE_FORMAT:
                raise ValueError(f"{self.zarr_path} is not a d2hc run store (format {STORE_FORMAT})")
            self._group = group
        return self._group

    def _array(self, name: str):
        if name not in self._arrays:
            # write_empty_chunks: a view whose data equals the fill value still gets its chunk,
            # so a missing chunk always means unwritten or lost data
            self._arrays[name] = self._open_group()[name].with_config({"write_empty_chunks": True})
        return self._arrays[name]

    @property
    def shape(self) -> tuple[int, int, int]:
        """(V, H, W) of the per-view image arrays."""
        a = self._open_group().attrs
        return int(a["num_views"]), int(a["height"]), int(a["width"])

    @property
    def config(self) -> dict:
        """The resolved config recorded by the last run."""
        return dict(self._open_group().attrs["config"])

    def _check_layout(self, num_views, height, width) -> None:
        have = self.shape
        if have != (num_views, height, width):
            raise IncompatibleStoreError(
                f"run store {self.zarr_path} holds {have[0]} views of {have[1]}x{have[2]} (HxW) but "
                f"this run has {num_views} views of {height}x{width}; use a new output folder "
                f"or delete {self.path}")

    # --- fingerprints and restarts ----------------------------------------------------------
    def recorded_fingerprints(self) -> dict[str, dict[str, str]]:
        """Per stage, the fingerprints of its direct inputs when its markers were last cleared."""
        return {k: dict(v) for k, v in self._open_group().attrs["stages"].items()}

    def changed_inputs(self, fingerprints: dict) -> dict[str, list[str]]:
        """Per stage with a change, the names of its direct inputs whose fingerprint differs."""
        fingerprints = _check_fingerprints(fingerprints, self.registry)
        recorded = self.recorded_fingerprints()
        out = {}
        for spec in self.registry:
            changed = [n for n in spec.fingerprints
                       if recorded.get(spec.name, {}).get(n) != fingerprints[n]]
            if changed:
                out[spec.name] = changed
        return out

    def _adopt_new_stages(self, fingerprints: dict) -> None:
        """Record the fingerprints of stages that a store made by an older d2hc does not know
        (they never ran there, so nothing of theirs can be stale)."""
        recorded = self.recorded_fingerprints()
        new = [s for s in self.registry if s.name not in recorded]
        if new:
            recorded.update({s.name: {n: fingerprints[n] for n in s.fingerprints} for s in new})
            self._open_group().attrs.update({"stages": recorded})

    def check_compatible(self, fingerprints: dict) -> list[str]:
        """Stages the new fingerprints invalidate, in run order: each changed stage and every
        stage downstream of it."""
        invalid = {n for changed in self.changed_inputs(fingerprints)
                   for n in self.registry.downstream(changed)}
        return [n for n in self.registry.names if n in invalid]

    def _incompatibility_message(self, fingerprints: dict, invalid: list[str]) -> str:
        changes = "; ".join(f"{stage}: {', '.join(names)} changed"
                            for stage, names in self.changed_inputs(fingerprints).items())
        return (f"run store {self.path} was made with other inputs ({changes}); the results of "
                f"{', '.join(invalid)} would be stale. Rerun with --restart-from {invalid[0]} "
                f"(redoes {invalid[0]} and the stages downstream of it) or use a new output "
                "folder")

    def restart_from(self, stage: str, fingerprints: dict | None = None,
                     config: dict | None = None) -> None:
        """Clear the done markers and failure records of ``stage`` and every stage downstream
        of it (driver only).

        With ``fingerprints``, record them for those stages; it is an error when they also
        invalidate a stage that is not downstream of ``stage``. Markers are cleared before the
        fingerprints are recorded, so an interrupted restart is refused again on the next run
        instead of trusting stale markers. The data arrays are left as they are: their views
        are rewritten when redone.
        """
        cleared = self.registry.downstream(stage)
        if fingerprints is not None:
            fingerprints = _check_fingerprints(fingerprints, self.registry)
            kept = [n for n in self.check_compatible(fingerprints) if n not in cleared]
            if kept:
                raise IncompatibleStoreError(
                    self._incompatibility_message(fingerprints, self.check_compatible(fingerprints))
                    + f" (--restart-from {stage} would keep stale {kept[0]} results)")
        self.clear(cleared)
        group = self._open_group()
        if fingerprints is not None:
            stages = self.recorded_fingerprints()
            for spec in self.registry:
                if spec.name in cleared:
                    stages[spec.name] = {n: fingerprints[n] for n in spec.fingerprints}
            group.attrs.update({"stages": stages})
        if config is not None:
            group.attrs.update({"config": _json_ready(config, "run store config")})

    def clear(self, stages) -> None:
        """Drop every done marker and failure record of ``stages`` (driver only); each stage
        is cleared all at once."""
        for name in stages:
            self._stage(name)
            for kind in ("done", "failures"):
                self.location.remove_folder(f"{kind}/{name}")

    # --- keys and markers -------------------------------------------------------------------
    def _key_file(self, stage: str, key) -> str:
        spec = self._stage(stage)
        if spec.keyed_by == "view":
            if isinstance(key, (bool, np.bool_)) or not isinstance(key, (int, np.integer)):
                raise TypeError(f"stage {stage}: keys are view indices (int), got {key!r}")
            if not 0 <= key < self.shape[0]:
                raise IndexError(f"stage {stage}: view {key} out of range 0..{self.shape[0] - 1}")
            return f"{int(key):06d}"
        if not isinstance(key, str) or not _KEY.match(key):
            raise ValueError(f"stage {stage}: keys are names of letters, digits, '_', '.', '-', "
                             f"got {key!r}")
        return key

    def _parse_key(self, stage: str, name: str):
        return int(name) if self._stage(stage).keyed_by == "view" else name

    def _marker(self, kind: str, stage: str, key) -> str:
        """The marker's name in the run folder."""
        return f"{kind}/{stage}/{self._key_file(stage, key)}.json"

    def is_done(self, stage: str, key, verify: bool = False) -> bool:
        """True when ``key`` of ``stage`` is marked done.

        With ``verify`` (view stages), also read back the key's chunks; a missing or corrupt
        chunk removes the marker and returns False, so the view is redone.
        """
        marker = self._marker("done", stage, key)
        if not self.location.exists(marker):
            return False
        if verify and self._stage(stage).keyed_by == "view" and self.damaged_arrays(stage, key):
            self.location.remove(marker)
            return False
        return True

    def mark_done(self, stage: str, key, info: dict | None = None) -> None:
        """Mark ``key`` done (after all its outputs are written) and drop any failure record."""
        marker = self._marker("done", stage, key)
        record = {"stage": stage, "key": key if isinstance(key, str) else int(key),
                  "time_utc": _now_utc(), "host": socket.gethostname(), "pid": os.getpid(),
                  **(info or {})}
        _write_json(self.location, marker,
                    _json_ready(record, f"done marker {self.location.display(marker)}"))
        self.location.remove(self._marker("failures", stage, key))

    def done_record(self, stage: str, key) -> dict | None:
        """The JSON of ``key``'s done marker (with the ``info`` given to ``mark_done``), or None."""
        try:
            return json.loads(self.location.read_bytes(self._marker("done", stage, key)))
        except FileNotFoundError:
            return None

    def forget(self, stage: str, key) -> None:
        """Drop ``key``'s done marker and failure record, so it is redone (driver only)."""
        self.location.remove(self._marker("done", stage, key))
        self.location.remove(self._marker("failures", stage, key))

    def mark_failed(self, stage: str, key, error: BaseException | str,
                    label: str | None = None) -> None:
        """Record that ``key`` failed with ``error`` (kept for ``d2hc status``); it is not done."""
        if isinstance(error, BaseException):
            message = f"{type(error).__name__}: {error}"
            trace = "".join(traceback.format_exception(error))
        else:
            message, trace = str(error), None
        self.location.remove(self._marker("done", stage, key))
        _write_json(self.location, self._marker("failures", stage, key), {
            "stage": stage, "key": key if isinstance(key, str) else int(key), "label": label,
            "error": message, "traceback": trace, "time_utc": _now_utc(),
            "host": socket.gethostname(), "pid": os.getpid()})

    def _listed(self, kind: str, stage: str) -> list:
        folder = f"{kind}/{self._stage(stage).name}"
        names = [n[:-5] for n in self.location.list(folder)
                 if n.endswith(".json") and not n.startswith(".")]
        return sorted(self._parse_key(stage, n) for n in names)

    def done_keys(self, stage: str) -> list:
        """Keys of ``stage`` marked done, sorted (ints for view stages)."""
        return self._listed("done", stage)

    def done_times(self, stage: str) -> dict:
        """{key: its done marker's modification time (Unix seconds; None where the store gives
        none)} for the keys of ``stage`` marked done: one listing, no marker read."""
        listed = self.location.list_files(f"done/{self._stage(stage).name}")
        return {self._parse_key(stage, name[:-5]): mtime for name, (_, mtime) in listed.items()
                if name.endswith(".json") and "/" not in name and not name.startswith(".")}

    def chunk_sizes(self, name: str, views) -> np.ndarray:
        """(len(views),) int64: the size in bytes of array ``name``'s chunk of each of
        ``views``, -1 where there is none; no chunk is read (a local folder: one ``stat`` per
        chunk, cheaper than walking its nested chunk folders; object storage: one listing)."""
        array = self._array(name)
        rest = (0,) * (array.ndim - 1)
        keys = [array.metadata.encode_chunk_key((int(v),) + rest) for v in views]
        if self.location.is_local:
            folder = self.location.local_path(f"{ZARR_NAME}/{name}")
            return np.array([_file_size(folder / key) for key in keys], dtype=np.int64)
        listed = self.location.list_files(f"{ZARR_NAME}/{name}")
        return np.array([listed.get(key, (-1, None))[0] for key in keys], dtype=np.int64)

    def done_mask(self, stage: str) -> np.ndarray:
        """(V,) bool: which views a view stage has marked done."""
        if self._stage(stage).keyed_by != "view":
            raise ValueError(f"done_mask: stage {stage} is not keyed by view")
        mask = np.zeros(self.shape[0], dtype=bool)
        mask[np.asarray(self.done_keys(stage), dtype=np.int64)] = True
        return mask

    def summary(self) -> list[tuple[str, int, int, int | None]]:
        """Per stage in pipeline order: (stage, done, failed, total keys or None when not known)."""
        num_views = self.shape[0]
        return [(s.name, len(self.done_keys(s.name)), len(self._listed("failures", s.name)),
                 num_views if s.keyed_by == "view" else 1 if s.keyed_by == "run" else None)
                for s in self.registry]

    def failures(self, stage: str | None = None) -> list[FailureRecord]:
        """Failure records of one stage, or of all stages in pipeline order."""
        out = []
        for name in self.registry.names if stage is None else (stage,):
            for key in self._listed("failures", name):
                path = self._marker("failures", name, key)
                try:
                    data = json.loads(self.location.read_bytes(path))
                    out.append(FailureRecord(name, key, data.get("label"), data["error"],
                                             data.get("traceback"), data["time_utc"],
                                             data["host"], int(data["pid"])))
                except (OSError, ValueError, KeyError) as exc:
                    out.append(FailureRecord(name, key, None,
                                             f"unreadable failure record "
                                             f"{self.location.display(path)}: {exc}",
                                             None, "", "", -1))
        return out

    # --- per-view data ----------------------------------------------------------------------
    def write_view(self, stage: str, view: int, info: dict | None = None, **arrays) -> None:
        """Write all of a view stage's arrays for ``view``, then mark it done.

        ``arrays`` must name exactly the stage's arrays (infer: depth, prob; filter:
        filtered_depth, mask, c_geo, num_consistent, ground_bounds, num_points), each of the
        per-view shape ((H, W), (4,) or ()) and castable to the stored dtype ('same_kind').
        Rewriting a done view first removes its marker, so an interrupted rewrite is redone.
        """
        specs = {a.name: a for a in self._stage_arrays(stage)}
        if self._stage(stage).keyed_by != "view":
            raise ValueError(f"write_view: stage {stage} stores no per-view arrays; use mark_done")
        if set(arrays) != set(specs):
            raise ValueError(f"write_view({stage}): expected arrays {sorted(specs)}, "
                             f"got {sorted(arrays)}")
        self._key_file(stage, view)
        _, height, width = self.shape
        ready = {}
        for name, value in arrays.items():
            spec, value = specs[name], np.asarray(arrays[name])
            item = (height, width) if spec.item_shape is None else spec.item_shape
            if value.shape != item or not np.can_cast(value.dtype, spec.dtype, "same_kind"):
                raise ValueError(f"write_view({stage}, view {view}): {name} must be {spec.dtype} "
                                 f"of shape {item}, got {value.dtype} of shape {value.shape}")
            ready[name] = value.astype(spec.dtype, copy=False)
        self.location.remove(self._marker("done", stage, view))
        for name, value in ready.items():
            if self.location.is_local and self._own_codecs(name):
                self._write_chunk_file(name, view, value)
            else:
                self._array(name)[int(view)] = value
        self.mark_done(stage, view, info)

    def _write_chunk_file(self, name: str, view: int, value: np.ndarray) -> None:
        """Array ``name``'s chunk of ``view`` written straight to its local file, in the bytes
        zarr writes (little-endian, zstd at ``ZSTD_LEVEL``, crc32c) and as zarr's local store
        writes it (a temporary file renamed into place): 0.3 ms against about 2 ms through
        zarr's chunk pipeline, for each of a view's six filter arrays."""
        array = self._array(name)
        data = np.ascontiguousarray(value, dtype=array.dtype.newbyteorder("<"))
        if data.size != int(np.prod(array.chunks[1:])):
            raise ValueError(f"{name} of view {view}: {data.size} values for a chunk of "
                             f"{array.chunks[1:]}")
        body = self._zstd.encode(data.tobytes())
        path = self._chunk_path(name, view)
        staged = temporary_name(path)
        try:
            try:
                f = open(staged, "wb")
            except FileNotFoundError:   # the view's first chunk of this array: its folders
                path.parent.mkdir(parents=True, exist_ok=True)
                f = open(staged, "wb")
            with f:
                f.write(body)
                f.write(crc32c.crc32c(body).to_bytes(4, "little"))
            os.replace(staged, path)
        except BaseException:
            staged.unlink(missing_ok=True)
            raise

    def _chunk_name(self, name: str, view: int) -> str:
        """The chunk of ``view`` of array ``name``, relative to the run folder."""
        array = self._array(name)
        coords = (int(view),) + (0,) * (array.ndim - 1)
        return f"{ZARR_NAME}/{name}/{array.metadata.encode_chunk_key(coords)}"

    def _chunk_path(self, name: str, view: int) -> Path:
        """The chunk's file, in a local run folder."""
        return self.location.local_path(self._chunk_name(name, view))

    def read(self, name: str, view: int) -> np.ndarray:
        """One view of array ``name``; CorruptChunkError when its chunk is missing or damaged.

        A local chunk in this store's encoding is decoded straight from its file (0.1 ms for a
        small view, against about 3 ms through zarr's chunk pipeline: the filter and fuse
        stages read every view and its neighbours); anything else, and a chunk that is missing
        or fails its checksum, goes through zarr, which names what is wrong."""
        if name not in {a.name for a in self.registry.arrays}:
            raise ValueError(f"unknown array {name!r}; arrays are "
                             f"{[a.name for a in self.registry.arrays]}")
        if not 0 <= view < self.shape[0]:
            raise IndexError(f"read({name}): view {view} out of range 0..{self.shape[0] - 1}")
        if self.location.is_local and self._own_codecs(name):
            rows = self._read_chunk_files(name, [int(view)])
            if rows is not None:
                return rows[0]
        chunk = self._chunk_name(name, view)
        path = self.location.display(chunk)
        missing = CorruptChunkError(f"{name} of view {view}: no chunk at {path} (not written "
                                    f"yet, or lost)", name, int(view), "missing")
        if self.location.is_local and not self.location.exists(chunk):
            raise missing
        try:
            return self._array(name)[int(view)]
        except _MissingChunk:   # on object storage (_StrictChunks)
            raise missing from None
        except (ValueError, RuntimeError) as exc:  # crc32c mismatch, undecodable zstd frame
            raise CorruptChunkError(f"{name} of view {view}: chunk {path} is corrupt ({exc})",
                                    name, int(view), "corrupt") from exc

    def read_views(self, name: str, views) -> np.ndarray:
        """(len(views), ...) rows ``views`` of array ``name`` in one zarr read (one round trip to
        zarr's I/O loop, not one per view). CorruptChunkError as ``read``: a missing chunk is
        found by its file, a damaged one by reading the views one by one."""
        if name not in {a.name for a in self.registry.arrays}:
            raise ValueError(f"unknown array {name!r}")
        views = [int(v) for v in views]
        num_views = self.shape[0]
        for v in views:
            if not 0 <= v < num_views:
                raise IndexError(f"read({name}): view {v} out of range 0..{num_views - 1}")
        if self.location.is_local:
            rows = self._read_chunk_files(name, views) if self._own_codecs(name) else None
            if rows is not None:
                return rows
            for v in views:                     # zarr would fill a missing chunk in silently
                if not self._chunk_path(name, v).exists():
                    return self.read(name, v)   # raises, naming the missing chunk
        try:
            return self._array(name).get_orthogonal_selection((np.asarray(views, np.int64),))
        except (_MissingChunk, ValueError, RuntimeError):  # missing (object storage) or damaged
            for v in views:
                self.read(name, v)              # raises, naming the chunk
            raise

    def _own_codecs(self, name: str) -> bool:
        """Whether array ``name``'s chunks are encoded as this store writes them: little-endian
        bytes (no byte order for one-byte types: masks, counts), zstd, crc32c
        (``_create_arrays``)."""
        if name not in self._own:
            array = self._array(name)
            codecs = array.metadata.codecs
            endian = getattr(codecs[0].endian, "value", codecs[0].endian)
            self._own[name] = ([type(c).__name__ for c in codecs]
                               == ["BytesCodec", "ZstdCodec", "Crc32cCodec"]
                               and (endian == "little"
                                    or (endian is None and array.dtype.itemsize == 1)))
        return self._own[name]

    def _read_chunk_files(self, name: str, views: list[int]) -> np.ndarray | None:
        """Rows ``views`` of array ``name`` decoded straight from their local chunk files (a
        file read, a checksum and a zstd decode each: about 25x faster than zarr's chunk
        pipeline for the per-view scalars the tile plan reads at 10,000 views); None when a
        chunk is missing, fails its checksum or does not decode to a view's bytes."""
        array = self._array(name)
        dtype, item = array.dtype.newbyteorder("<"), tuple(array.chunks[1:])
        rows = np.empty((len(views), *item), dtype=array.dtype)
        zstd = self._zstd
        for i, v in enumerate(views):
            try:
                body = _checked_body(self._chunk_path(name, v).read_bytes())
            except FileNotFoundError:
                return None
            if body is None:
                return None
            try:
                rows[i] = np.frombuffer(zstd.decode(body), dtype=dtype).reshape(item)
            except (RuntimeError, ValueError):   # not a zstd frame of this view's size
                return None
        return rows

    def chunk_intact(self, name: str, view: int) -> bool:
        """Whether array ``name``'s chunk of ``view`` is there and matches its crc32c checksum
        (the last 4 bytes, little-endian, over the compressed bytes before them: zarr's
        ``Crc32cCodec`` after zstd): what ``read`` checks, without decompressing."""
        try:
            data = self.location.read_bytes(self._chunk_name(name, view))
        except FileNotFoundError:
            return False
        return _checked_body(data) is not None

    def read_view(self, stage: str, view: int) -> dict[str, np.ndarray]:
        """All arrays a view stage wrote for ``view``, by name."""
        return {a.name: self.read(a.name, view) for a in self._stage_arrays(stage)}

    def damaged_arrays(self, stage: str, view: int) -> list[str]:
        """Names of the stage's arrays whose chunk for ``view`` is missing or corrupt
        (``chunk_intact``)."""
        return [spec.name for spec in self._stage_arrays(stage)
                if not self.chunk_intact(spec.name, view)]
