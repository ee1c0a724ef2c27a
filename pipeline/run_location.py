"""Where a run folder ``OUT`` lives: a local folder, or a prefix on object storage (``s3://...``).

``run_location(out)`` gives a ``RunLocation``: the file operations the run store, the stages and
``d2hc status`` make on ``OUT``, by names relative to it (``"done/infer/000003.json"``).

Local folders use ``pipeline.io.atomic`` as before: a new file is written beside its final name
and renamed into place, so readers see the old file or the whole new one.

Object storage (the fsspec schemes of ``OBJECT_STORES``; ``s3://`` needs the ``s3`` extra,
``s3fs``) has no rename and no append, but one upload of an object is atomic: readers see the old object or the whole new one,
never a part (a single PUT, or a multipart upload, which becomes visible only once complete). So
each file is written as one upload of its whole contents, after the data it vouches for; files
that libraries write themselves (GeoTIFF, LAZ, PLY) are written to a private local temporary
folder on the worker and uploaded when complete (``writing``). Removing a folder is not atomic
there: its objects are deleted in batches (the run store says why that is safe for markers).
Credentials and endpoint come from the standard places: for S3, botocore's environment
variables (``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_ENDPOINT_URL``,
``AWS_REGION``...) and files (``~/.aws/credentials``), or fsspec's own config
(``FSSPEC_S3_ENDPOINT_URL``...: ``fsspec.config``).
"""

from __future__ import annotations

import contextlib
import functools
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from pipeline.io.atomic import arrays_bytes, remove_folder, write_bytes_atomic

_URL = re.compile(r"^([A-Za-z][A-Za-z0-9+.-]*)://(.*)$")
OBJECT_STORES = ("s3", "gs", "gcs", "az", "abfs")
"""URL schemes a run folder may have (fsspec's object stores; each needs its package: s3fs,
gcsfs, adlfs). Only ``s3`` is tested."""


class RunLocationError(ValueError):
    """An ``OUT`` URL that cannot be used (bad URL, missing bucket, no credentials): one line."""


def is_url(out: str | os.PathLike) -> bool:
    """True when ``out`` is written as a URL (``s3://bucket/run``), not a local path."""
    return bool(_URL.match(os.fspath(out)))


def join(out: str | os.PathLike, name: str) -> str:
    """``out``/``name`` as text: for messages and records (a URL keeps its ``//``)."""
    return f"{os.fspath(out).rstrip('/')}/{name}" if is_url(out) else str(Path(out) / name)


class RunLocation:
    """The run folder ``url`` (a local path or an fsspec URL); names are relative to it."""

    def __init__(self, url: str | os.PathLike):
        text = os.fspath(url)
        match = _URL.match(text)
        self.fs = self.scheme = None
        if match is None:
            self.url = str(Path(text))
            return
        scheme, rest = match.group(1).lower(), match.group(2).rstrip("/")
        if scheme == "file":
            raise RunLocationError(f"OUT {text}: a file:// URL; give the path itself "
                                   f"(/{rest.lstrip('/')})")
        if scheme not in OBJECT_STORES:
            raise RunLocationError(f"OUT {text}: a {scheme}:// URL; expected a local folder or "
                                   f"an object store URL ({', '.join(OBJECT_STORES)}: "
                                   "s3://BUCKET/PREFIX)")
        if not rest or rest.startswith("/") or "//" in rest:
            raise RunLocationError(f"OUT {text}: expected {scheme}://BUCKET/PREFIX (a bucket "
                                   "and a prefix for the run folder)")
        import fsspec

        self.scheme, self.root = scheme, rest
        try:
            self.fs = fsspec.filesystem(scheme, **self.storage_options)
        except (ImportError, ValueError) as exc:
            extra = " (pip install 'd2hc[s3]')" if scheme == "s3" else ""
            raise RunLocationError(f"OUT {text}: no file system for {scheme}:// URLs{extra}: "
                                   f"{exc}") from exc
        self.url = f"{scheme}://{rest}"

    @property
    def is_local(self) -> bool:
        return self.fs is None

    def __repr__(self) -> str:
        return f"RunLocation({self.url!r})"

    def __reduce__(self):
        return (run_location, (self.url,))

    @property
    def storage_options(self) -> dict:
        """Options of the fsspec file system: no listings cache (other processes add and remove
        markers all the time); for S3 whole-object GETs (s3fs otherwise asks an object's size
        first, a second request for each small chunk or marker)."""
        options = {"use_listings_cache": False}
        if self.scheme == "s3":
            options["max_concurrency"] = 1
        return options

    @property
    def folder(self) -> Path | str:
        """The run folder as a local Path, or as its URL on object storage."""
        return Path(self.url) if self.is_local else self.url

    def display(self, name: str = "") -> str:
        """The full path or URL of ``name`` (of the folder itself when empty)."""
        return join(self.url, name) if name else self.url

    def local_path(self, name: str = "") -> Path:
        """The local path of ``name``; only for a local run folder."""
        if not self.is_local:
            raise ValueError(f"{self.display(name)} is on object storage, not a local path")
        return Path(self.url) / name if name else Path(self.url)

    def _key(self, name: str) -> str:
        return f"{self.root}/{name}" if name else self.root

    # --- reading -----------------------------------------------------------------------------
    def exists(self, name: str) -> bool:
        """True when the file ``name`` exists."""
        if self.is_local:
            return self.local_path(name).is_file()
        if self.scheme == "s3":   # one HEAD request (isfile also lists a missing key's "folder")
            bucket, _, key = self._key(name).partition("/")
            try:
                self.fs.call_s3("head_object", Bucket=bucket, Key=key)
            except FileNotFoundError:
                return False
            return True
        return self.fs.isfile(self._key(name))

    def read_bytes(self, name: str) -> bytes:
        """The contents of ``name``; FileNotFoundError when there is none."""
        if self.is_local:
            return self.local_path(name).read_bytes()
        return self.fs.cat_file(self._key(name))

    def read_text(self, name: str) -> str:
        return self.read_bytes(name).decode("utf-8")

    def list(self, folder: str) -> list[str]:
        """Names of the entries directly in ``folder`` (on object storage: its files),
        unsorted; empty when there is no such folder."""
        if self.is_local:
            try:
                with os.scandir(self.local_path(folder)) as entries:
                    return [e.name for e in entries]
            except (FileNotFoundError, NotADirectoryError):
                return []
        try:
            found = self.fs.ls(self._key(folder), detail=True, refresh=True)
        except FileNotFoundError:
            return []
        return [e["name"].rstrip("/").rsplit("/", 1)[-1] for e in found if e["type"] == "file"]

    def list_files(self, folder: str) -> dict[str, tuple[int, float | None]]:
        """Every file under ``folder``, at any depth: {path relative to ``folder``: (size in
        bytes, modification time in Unix seconds, or None where the store gives none)}; empty
        when there is no such folder. One recursive listing (object storage: a paged listing of
        the prefix, 1,000 objects a request on S3), no file is opened."""
        if self.is_local:
            root = self.local_path(folder)
            found: dict[str, tuple[int, float | None]] = {}
            stack = [(root, "")]
            while stack:
                path, rel = stack.pop()
                try:
                    with os.scandir(path) as entries:
                        for e in entries:
                            if e.is_dir(follow_symlinks=False):
                                stack.append((Path(e.path), f"{rel}{e.name}/"))
                            elif e.is_file(follow_symlinks=False):
                                st = e.stat(follow_symlinks=False)
                                found[rel + e.name] = (st.st_size, st.st_mtime)
                except (FileNotFoundError, NotADirectoryError):
                    continue
            return found
        prefix = self._key(folder).rstrip("/") + "/"
        try:
            entries = self.fs.find(prefix, detail=True, refresh=True)
        except FileNotFoundError:
            return {}
        return {name[len(prefix):]: (int(e.get("size") or 0), _mtime(e))
                for name, e in entries.items()
                if e.get("type", "file") == "file" and name.startswith(prefix)}

    @contextlib.contextmanager
    def reading(self, name: str) -> Iterator[Path]:
        """A local path holding ``name``'s contents, for readers that open files themselves:
        the file itself when local, else a private downloaded copy removed after the block."""
        if self.is_local:
            yield self.local_path(name)
            return
        with _private_folder() as folder:
            path = folder / name.rsplit("/", 1)[-1]
            try:
                self.fs.get_file(self._key(name), str(path))
            except FileNotFoundError:
                raise FileNotFoundError(f"no file {self.display(name)}") from None
            yield path

    # --- writing -----------------------------------------------------------------------------
    def write_bytes(self, name: str, data: bytes) -> None:
        """Write ``name`` whole: locally through a temporary file and a rename, on object storage
        as one upload."""
        if self.is_local:
            path = self.local_path(name)
            path.parent.mkdir(parents=True, exist_ok=True)
            write_bytes_atomic(path, data)
        else:
            self.fs.pipe_file(self._key(name), data)

    def write_text(self, name: str, text: str) -> None:
        self.write_bytes(name, text.encode("utf-8"))

    def write_arrays(self, name: str, array=None, **arrays) -> None:
        """``name`` as ``.npy`` of ``array`` or ``.npz`` of ``arrays``, written whole."""
        self.write_bytes(name, arrays_bytes(array, **arrays))

    @contextlib.contextmanager
    def writing(self, name: str) -> Iterator[Path]:
        """A local path at which to write ``name`` with a writer that writes files atomically
        (``pipeline.io``'s): locally the final path (its folder made), else a path in a private
        temporary folder, uploaded as one object when the block ends without an error (nothing
        is uploaded when the block leaves no file there)."""
        if self.is_local:
            path = self.local_path(name)
            path.parent.mkdir(parents=True, exist_ok=True)
            yield path
            return
        with _private_folder() as folder:
            path = folder / name.rsplit("/", 1)[-1]
            yield path
            if path.is_file():
                self.fs.put_file(str(path), self._key(name))

    def write_with(self, name: str, writer, *args, **kwargs) -> None:
        """``writer(path, *args, **kwargs)`` at the local path of ``name`` (``writing``)."""
        with self.writing(name) as path:
            writer(path, *args, **kwargs)

    def remove(self, name: str) -> None:
        """Delete file ``name``; nothing to do when there is none."""
        if self.is_local:
            self.local_path(name).unlink(missing_ok=True)
            return
        with contextlib.suppress(FileNotFoundError):
            self.fs.rm_file(self._key(name))

    def remove_folder(self, folder: str) -> None:
        """Delete ``folder`` and everything in it: locally all at once (a rename, then the
        deletion), on object storage in batches (one listing, then bulk deletes)."""
        if self.is_local:
            remove_folder(self.local_path(folder))
            return
        found = self.fs.find(self._key(folder))
        if found:
            self.fs.rm(found)

    # --- zarr --------------------------------------------------------------------------------
    def zarr_store(self, name: str):
        """What ``zarr.open_group`` opens for the group at ``name``: a local path, or a
        ``zarr.storage.FsspecStore`` on the object store."""
        if self.is_local:
            return self.local_path(name)
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(self.display(name), storage_options=self.storage_options)

    # --- checks ------------------------------------------------------------------------------
    def check_reachable(self) -> None:
        """``RunLocationError`` naming the URL when its bucket is missing or cannot be reached
        or listed with the credentials found (object storage; local folders: ``pipeline.disk``).
        Writing is not tried (it would leave an object): a bucket that may be read but not
        written fails at the first write, with the store's error."""
        if self.is_local:
            return
        bucket = self.root.split("/", 1)[0]
        try:
            self.fs.ls(bucket, refresh=True)
        except FileNotFoundError:
            raise RunLocationError(f"OUT {self.url}: no bucket {bucket!r} at that endpoint; "
                                   "expected an existing bucket (create it first)") from None
        except PermissionError as exc:
            raise RunLocationError(f"OUT {self.url}: access to bucket {bucket!r} denied "
                                   f"({_first_line(exc)}); expected credentials that may "
                                   "read and write it (AWS_ACCESS_KEY_ID, "
                                   "AWS_SECRET_ACCESS_KEY or ~/.aws/credentials)") from None
        except Exception as exc:  # botocore's NoCredentialsError, endpoint errors
            raise RunLocationError(f"OUT {self.url}: cannot reach bucket {bucket!r} "
                                   f"({type(exc).__name__}: {_first_line(exc)}); expected "
                                   "credentials (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY) "
                                   "and an endpoint (AWS_ENDPOINT_URL) that reach it") from None


def _mtime(entry: dict) -> float | None:
    """An fsspec listing entry's modification time in Unix seconds (s3fs: ``LastModified``, a
    datetime; other stores: ``mtime`` or ``last_modified``), or None."""
    for field in ("LastModified", "mtime", "last_modified", "updated"):
        value = entry.get(field)
        if value is None:
            continue
        if hasattr(value, "timestamp"):
            return float(value.timestamp())
        try:
            return float(value)
        except (TypeError, ValueError):
            continue
    return None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


@contextlib.contextmanager
def _private_folder() -> Iterator[Path]:
    folder = Path(tempfile.mkdtemp(prefix="d2hc-"))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


@functools.lru_cache(maxsize=16)
def _cached(url: str) -> RunLocation:
    return RunLocation(url)


def run_location(out: str | os.PathLike) -> RunLocation:
    """The ``RunLocation`` of ``out`` (one per URL and process: a file system client is made
    once)."""
    if isinstance(out, RunLocation):
        return out
    return _cached(os.fspath(out))


@contextlib.contextmanager
def fetched(path: str | os.PathLike) -> Iterator[Path]:
    """A local path holding the file ``path``: itself, or for a URL (``s3://b/run/dsm.tif``) a
    private downloaded copy removed after the block."""
    if not is_url(path):
        yield Path(path)
        return
    folder, _, name = os.fspath(path).rstrip("/").rpartition("/")
    with run_location(folder).reading(name) as local:
        yield local
