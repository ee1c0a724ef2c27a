"""``d2hc sfm`` is reproducible: two runs of the command on the same photos with the same
settings (seed 0, the default; one thread) give the same model, bit for bit. COLMAP's own
default seeds its random sampling (pair verification, the mapper) from the clock, and on the
12 caliterra test photos at 320 px one such run registered 3 of them where the others
registered 12."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from pipeline.pycolmap_import import pycolmap

PHOTOS = Path(__file__).resolve().parents[1] / "data" / "caliterra" / "photos"


def _sfm(workspace: Path) -> dict[str, np.ndarray]:
    """{photo: camera centre} of ``d2hc sfm`` run in a process of its own."""
    subprocess.run([sys.executable, "-m", "pipeline.cli", "sfm", str(PHOTOS), str(workspace),
                    "--max-size", "320", "--parallel", "local", "--threads", "1", "--no-progress"],
                   check=True, capture_output=True)
    rec = pycolmap.Reconstruction(str(workspace / "sparse" / "0"))
    return {img.name: np.asarray(img.projection_center()) for img in rec.images.values()}


def test_two_runs_with_the_same_settings_give_the_same_model(tmp_path):
    first, second = _sfm(tmp_path / "a"), _sfm(tmp_path / "b")
    assert len(first) == 12 and sorted(first) == sorted(second)
    for name in first:   # clock-seeded runs placed them 10-16 m apart
        np.testing.assert_array_equal(first[name], second[name], err_msg=name)
