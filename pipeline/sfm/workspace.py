"""The files of a ``d2hc sfm`` workspace, and how ``d2hc run`` finds its georeference.

Layout (a COLMAP workspace that ``d2hc run`` and ``d2hc info`` read as it is)::

    WORKSPACE/images/NAME.jpg     upright copies of the photos at ``sfm.max_size_px``, with EXIF
    WORKSPACE/database.db         COLMAP's features and matches (reused on a rerun)
    WORKSPACE/mapping/<k>/        every model the mapper made
    WORKSPACE/sparse/0/           the model d2hc uses (the largest), in the CRS less the offset
    WORKSPACE/d2hc_sfm.json       what was done: photos, registered and left out (with why),
                                  cameras, errors, the georeference, seconds per step

Convention: with a georeference, model coordinates + ``offset`` = coordinates in ``crs`` (X
east, Y north, Z the GPS altitude, metres): the model keeps whole kilometres out of its floats,
and ``Scene.world_offset`` adds them back in every product.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SUMMARY_FILE = "d2hc_sfm.json"
IMAGES_DIR, DATABASE_FILE, MAPPING_DIR, MODEL_DIR = "images", "database.db", "mapping", "sparse/0"


@dataclass(frozen=True)
class Georeference:
    """The CRS of a workspace's model and the offset its coordinates leave out."""

    crs: str
    offset: np.ndarray
    """(3,) float64 metres: CRS coordinates = model coordinates + offset."""


def read_georeference(root: str | Path) -> Georeference | None:
    """The georeference ``d2hc sfm`` recorded in ``root`` (None: not an sfm workspace, or one
    without GPS); ValueError naming the file when it is unreadable."""
    path = Path(root) / SUMMARY_FILE
    if not path.is_file():
        return None
    try:
        georef = json.loads(path.read_text()).get("georeference")
        if georef is None:
            return None
        offset = np.asarray(georef["offset_m"], dtype=np.float64)
        if offset.shape != (3,) or not np.isfinite(offset).all():
            raise ValueError(f"offset_m {georef['offset_m']!r} is not 3 finite numbers")
        return Georeference(str(georef["crs"]), offset)
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: field 'georeference' unreadable ({exc}); expected "
                         "{'crs': 'EPSG:...', 'offset_m': [x, y, z]}") from exc
