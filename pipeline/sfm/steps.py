"""The steps of ``d2hc sfm`` before mapping, with pycolmap: upright copies, SIFT features per
camera group, matching. The local path runs them in this process on COLMAP's threads; the Dask
path (``pipeline.sfm.parallel``) runs them per batch.
"""

from __future__ import annotations

from pathlib import Path

from PIL import Image, ImageOps

from pipeline.io.atomic import atomic_path
from pipeline.pycolmap_import import pycolmap
from pipeline.sfm.options import SfmOptions
from pipeline.sfm.photos import Photo, PhotoFolder, camera_groups
from pipeline.sfm.workspace import DATABASE_FILE, IMAGES_DIR


def write_copies(photos: PhotoFolder, images_dir: Path, max_size_px: int) -> None:
    """Upright copies at ``max_size_px`` (never upscaled), EXIF kept with orientation 1; a copy
    already there is kept (each written atomically)."""
    images_dir.mkdir(parents=True, exist_ok=True)
    for photo in photos.photos:
        write_copy(photo, images_dir, max_size_px)


def write_copy(photo: Photo, images_dir: Path, max_size_px: int) -> None:
    """The upright copy of ``photo`` in ``images_dir`` (see ``write_copies``), unless it is
    there already."""
    target = images_dir / photo.name
    if target.is_file():
        return
    with Image.open(photo.path) as image:
        exif = image.getexif()
        for ifd in (0x8825, 0x8769):
            exif.get_ifd(ifd)                  # loaded, so that tobytes writes them back
        upright = ImageOps.exif_transpose(image).convert("RGB")
    exif[0x0112] = 1
    scale = max_size_px / max(upright.size)
    if scale < 1:
        size = (max(1, round(upright.width * scale)), max(1, round(upright.height * scale)))
        upright = upright.resize(size, Image.Resampling.LANCZOS)
    fmt = "JPEG" if target.suffix.lower() in (".jpg", ".jpeg") else None
    with atomic_path(target) as tmp:   # keeps the suffix, from which PIL picks other formats
        upright.save(tmp, format=fmt, quality=95, exif=exif.tobytes())


def extract_features(photos: PhotoFolder, workspace: Path, options: SfmOptions) -> None:
    """SIFT features of every copy into the database; one camera per camera group."""
    database = workspace / DATABASE_FILE
    done = names_with_keypoints(database)
    for group in camera_groups(photos.photos).values():
        names = [p.name for p in group if p.name not in done]
        if names:
            extract_group(database, workspace / IMAGES_DIR, names, options, options.num_threads)


def extract_group(database: Path, images_dir: Path, names: list[str], options: SfmOptions,
                  num_threads: int) -> None:
    """SIFT features of the copies ``names`` (photos of one camera group) into ``database``,
    with one camera for them all."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_size_px
    extraction.num_threads = num_threads
    extraction.sift.max_num_features = options.max_num_features
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    pycolmap.extract_features(database, images_dir, image_names=names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)


def names_with_keypoints(database: Path) -> set[str]:
    """Names of the images whose keypoints ``database`` holds (empty when there is no file)."""
    if not Path(database).is_file():
        return set()
    db = pycolmap.Database.open(str(database))
    try:
        return {img.name for img in db.read_all_images() if db.exists_keypoints(img.image_id)}
    finally:
        db.close()


def choose_matcher(photos: PhotoFolder, options: SfmOptions) -> str:
    """The matcher ``options.matcher`` means for these photos."""
    if options.matcher != "auto":
        if options.matcher == "spatial" and not any(p.has_gps for p in photos.photos):
            raise ValueError(f"{photos.root}: sfm matcher spatial needs GPS in the photos' EXIF; "
                             "none has it (use exhaustive or sequential)")
        return options.matcher
    if len(photos.photos) <= options.exhaustive_max_photos:
        return "exhaustive"
    return "spatial" if sum(p.has_gps for p in photos.photos) >= 3 else "sequential"


def matching_options(num_threads: int) -> "pycolmap.FeatureMatchingOptions":
    """COLMAP's matching settings of ``d2hc sfm`` (SIFT on the CPU)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    return matching


def verification_options(options: SfmOptions) -> "pycolmap.TwoViewGeometryOptions":
    """COLMAP's two-view verification settings of ``d2hc sfm``: its defaults, seeded."""
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = options.random_seed
    return verification


def pairing_options(matcher: str, options: SfmOptions):
    """The pairing settings of ``matcher`` (exhaustive, spatial or sequential)."""
    if matcher == "exhaustive":
        return pycolmap.ExhaustivePairingOptions()
    if matcher == "spatial":
        pairing = pycolmap.SpatialPairingOptions()
        pairing.max_num_neighbors = options.spatial_neighbors
        return pairing
    return pycolmap.SequentialPairingOptions()


def match(workspace: Path, matcher: str, options: SfmOptions) -> None:
    """Match and verify image pairs (COLMAP skips the pairs it has already matched)."""
    database = workspace / DATABASE_FILE
    common = dict(matching_options=matching_options(options.num_threads),
                  pairing_options=pairing_options(matcher, options),
                  verification_options=verification_options(options), device=pycolmap.Device.cpu)
    run = {"exhaustive": pycolmap.match_exhaustive, "spatial": pycolmap.match_spatial,
           "sequential": pycolmap.match_sequential}[matcher]
    run(database, **common)
