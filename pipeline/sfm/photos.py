"""A folder of drone photos: what each photo's EXIF says, and the folder's problems.

``scan_photos`` decodes every file once (a corrupt JPEG or a file that is no image is set aside
with the reason), reads EXIF (GPS latitude, longitude, altitude; focal length; make, model;
orientation) and drops exact duplicates (same pixels' file bytes). ``camera_groups`` puts the
photos of one physical camera together: same make, model, size and focal length.

Convention: GPS in degrees (WGS 84), east and north positive; altitude in metres as the EXIF
stores it (above sea level); sizes (width, height) in pixels after EXIF orientation.
"""

from __future__ import annotations

import calendar
import hashlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from PIL import ExifTags, Image, UnidentifiedImageError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
_GPS_IFD, _EXIF_IFD = 0x8825, 0x8769
_ORIENTATION = 0x0112


@dataclass(frozen=True)
class Photo:
    """One photo of the folder, as its EXIF describes it."""

    path: Path
    width: int
    height: int
    """Pixels after the EXIF orientation is applied."""
    make: str = ""
    model: str = ""
    focal_mm: float | None = None
    orientation: int = 1
    """EXIF orientation (1 = upright as stored; 6 and 8: rotated a quarter turn)."""
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    taken_s: float | None = None
    """When it was taken (EXIF DateTimeOriginal and SubSecTimeOriginal), seconds from an epoch of
    the camera's clock: only differences between photos mean anything."""

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def has_gps(self) -> bool:
        return self.lat_deg is not None and self.lon_deg is not None

    @property
    def camera_key(self) -> tuple:
        """Photos with the same key come from one camera (one set of intrinsics)."""
        return (self.make, self.model, self.width, self.height, self.focal_mm)


@dataclass(frozen=True)
class PhotoFolder:
    """The usable photos of a folder, and the files set aside with the reason for each."""

    root: Path
    photos: tuple[Photo, ...]
    skipped: dict[str, str] = field(default_factory=dict)
    """file name -> why it is not used (not an image, corrupt, duplicate of another)."""

    def warnings(self) -> list[str]:
        """One line per problem a user should know about before SfM runs."""
        lines = [f"{self.root / name}: {why}" for name, why in sorted(self.skipped.items())]
        no_gps = [p.name for p in self.photos if not p.has_gps]
        if no_gps and len(no_gps) == len(self.photos):
            lines.append(f"{self.root}: no photo has GPS in its EXIF; the model stays in a local "
                         "frame and the products in the local ground frame")
        elif no_gps:
            lines.append(f"{self.root}: {len(no_gps)} of {len(self.photos)} photos have no GPS "
                         f"(e.g. {no_gps[0]}); georeferencing uses the others")
        no_exif = [p.name for p in self.photos if p.focal_mm is None]
        if no_exif:
            lines.append(f"{self.root}: {len(no_exif)} photos have no EXIF focal length (e.g. "
                         f"{no_exif[0]}); SfM starts from a guessed focal length")
        rotated = [p.name for p in self.photos if p.orientation != 1]
        if rotated:
            lines.append(f"{self.root}: {len(rotated)} photos are stored rotated (EXIF "
                         f"orientation, e.g. {rotated[0]}); their copies are written upright")
        groups = camera_groups(self.photos)
        if len(groups) > 1:
            described = "; ".join(f"{k[0]} {k[1]} {k[2]}x{k[3]} {k[4]} mm: {len(v)}"
                                  for k, v in groups.items())
            lines.append(f"{self.root}: photos from {len(groups)} cameras ({described}); each "
                         "gets its own intrinsics")
        return lines


def _degrees(dms, ref) -> float | None:
    try:
        d, m, s = (float(x) for x in dms)
    except (TypeError, ValueError):
        return None
    value = d + m / 60.0 + s / 3600.0
    return -value if str(ref).upper() in ("S", "W") else value


def _taken_s(stamp, subsec) -> float | None:
    """EXIF ``YYYY:MM:DD HH:MM:SS`` (and its fraction ``subsec``, digits) as seconds, None
    when absent or malformed."""
    try:
        seconds = calendar.timegm(time.strptime(_text(stamp), "%Y:%m:%d %H:%M:%S"))
    except ValueError:
        return None
    fraction = _text(subsec)
    return float(seconds) + (float(f"0.{fraction}") if fraction.isdigit() else 0.0)


def _text(value) -> str:
    return str(value).strip().strip("\x00").strip() if value is not None else ""


def read_photo(path: Path) -> Photo:
    """The EXIF of ``path`` (decoding the whole image to catch truncated files); ValueError
    naming the file when it is not a readable image."""
    try:
        with Image.open(path) as image:
            exif = image.getexif()
            image.load()                       # a truncated JPEG fails here, not later
            width, height = image.size
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise ValueError(f"not a readable image ({type(exc).__name__}: {exc})") from exc
    orientation = int(exif.get(_ORIENTATION, 1) or 1)
    if orientation in (5, 6, 7, 8):
        width, height = height, width
    gps = exif.get_ifd(_GPS_IFD)
    sub = exif.get_ifd(_EXIF_IFD)
    focal = sub.get(ExifTags.Base.FocalLength)
    lat = _degrees(gps.get(ExifTags.GPS.GPSLatitude), gps.get(ExifTags.GPS.GPSLatitudeRef, "N"))
    lon = _degrees(gps.get(ExifTags.GPS.GPSLongitude), gps.get(ExifTags.GPS.GPSLongitudeRef, "E"))
    alt = gps.get(ExifTags.GPS.GPSAltitude)
    below = gps.get(ExifTags.GPS.GPSAltitudeRef) in (1, b"\x01")
    return Photo(path=path, width=width, height=height, make=_text(exif.get(ExifTags.Base.Make)),
                 model=_text(exif.get(ExifTags.Base.Model)),
                 focal_mm=float(focal) if focal else None, orientation=orientation,
                 lat_deg=lat, lon_deg=lon,
                 alt_m=None if alt is None else (-float(alt) if below else float(alt)),
                 taken_s=_taken_s(sub.get(ExifTags.Base.DateTimeOriginal),
                                  sub.get(ExifTags.Base.SubsecTimeOriginal)))


def scan_photos(folder: str | Path) -> PhotoFolder:
    """Every photo in ``folder`` (not recursive, sorted by name); ValueError when none is
    usable. Non-images, unreadable images and byte-identical duplicates are set aside."""
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: photo folder does not exist")
    photos, skipped, seen = [], {}, {}
    for path in sorted(p for p in root.iterdir() if p.is_file() and not p.name.startswith(".")):
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            skipped[path.name] = f"not a photo (expected {', '.join(IMAGE_SUFFIXES)}); skipped"
            continue
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        if digest in seen:
            skipped[path.name] = f"the same file as {seen[digest]}; skipped"
            continue
        try:
            photos.append(read_photo(path))
        except ValueError as exc:
            skipped[path.name] = f"{exc}; skipped"
            continue
        seen[digest] = path.name
    if not photos:
        why = f" ({len(skipped)} files set aside, e.g. {next(iter(skipped.items()))})" if skipped \
            else ""
        raise ValueError(f"{root}: no usable photos; expected JPEG/PNG/TIFF files{why}")
    return PhotoFolder(root=root, photos=tuple(photos), skipped=skipped)


def camera_groups(photos) -> dict[tuple, list[Photo]]:
    """Photos by ``Photo.camera_key``, in the order the keys first appear."""
    groups: dict[tuple, list[Photo]] = {}
    for photo in photos:
        groups.setdefault(photo.camera_key, []).append(photo)
    return groups
