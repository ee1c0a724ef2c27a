"""Image and ground-truth depth reading: colour order, transforms, errors naming files."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.image_io import _header_size, image_size, read_depth_gt, read_image, write_image
from pipeline.io.pfm import write_pfm
from pipeline.scene import ImageTransform, View


def _view(path, size, transform=None, depth_gt_path=None):
    w, h = transform.size if transform else size
    return View(name="v", image_path=path, width=w, height=h, K=np.eye(3),
                cam_from_world=np.eye(4), depth_gt_path=depth_gt_path, transform=transform)


def test_read_image_is_rgb_at_view_size(tmp_path):
    bgr = np.zeros((6, 8, 3), np.uint8)
    bgr[2, 5] = (255, 0, 0)  # pure blue in OpenCV's BGR order
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), bgr)
    rgb = read_image(_view(path, (8, 6)))
    assert rgb.shape == (6, 8, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[2, 5]) == (0, 0, 255)
    assert image_size(path) == (8, 6)


def test_read_image_applies_crop(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 255, (10, 12, 3), dtype=np.uint8)
    path = tmp_path / "a.png"
    write_image(path, rgb)
    t = ImageTransform((12, 10), (12, 10), (2, 1), (8, 8))
    np.testing.assert_array_equal(read_image(_view(path, (12, 10), t)), rgb[1:9, 2:10])


def test_image_size_mismatch_names_the_file(tmp_path):
    path = tmp_path / "small.png"
    cv2.imwrite(str(path), np.zeros((6, 8, 3), np.uint8))
    with pytest.raises(ValueError, match=r"small\.png: image is 8x6 px.*expects 16x12"):
        read_image(_view(path, (16, 12)))


def test_unreadable_image_names_the_file(tmp_path):
    path = tmp_path / "broken.jpg"
    path.write_bytes(b"not a jpeg")
    with pytest.raises(ValueError, match="broken.jpg"):
        read_image(_view(path, (8, 6)))
    with pytest.raises(ValueError, match="broken.jpg"):
        image_size(path)


def test_image_size_reads_the_header_of_every_kind_of_file_as_pil_does(tmp_path):
    """PNG and JPEG headers are read without PIL: baseline, progressive, behind a 40 kB EXIF
    block, with fill bytes before the frame, grey and 16-bit; other formats go to PIL; the
    12 caliterra test photos too."""
    from PIL import Image

    rgb = np.random.default_rng(1).integers(0, 255, (37, 53, 3), dtype=np.uint8)
    image = Image.fromarray(rgb)
    paths = {}
    for name, kwargs in {"a.png": {}, "b.jpg": {}, "c.jpg": {"progressive": True},
                         "d.tif": {}, "e.bmp": {}, "f.webp": {}}.items():
        paths[name] = tmp_path / name
        image.save(paths[name], **kwargs)
    exif = Image.Exif()
    exif[0x010E] = "x" * 40_000                     # ImageDescription: a long APP1 segment
    paths["g.jpg"] = tmp_path / "g.jpg"
    image.save(paths["g.jpg"], exif=exif.tobytes())
    data = paths["b.jpg"].read_bytes()               # FF FF FF before the first marker after SOI
    paths["h.jpg"] = tmp_path / "h.jpg"
    paths["h.jpg"].write_bytes(data[:2] + b"\xff\xff" + data[2:])
    paths["i.png"] = tmp_path / "i.png"
    Image.fromarray((rgb[..., 0].astype(np.uint16) * 200)).save(paths["i.png"])
    paths["j.png"] = tmp_path / "j.png"
    image.convert("L").save(paths["j.png"])
    photos = Path(__file__).resolve().parents[1] / "data" / "caliterra" / "photos"
    paths.update({p.name: p for p in sorted(photos.glob("*.jpg"))})
    for name, path in paths.items():
        with Image.open(path) as opened:
            assert image_size(path) == opened.size, name
        with open(path, "rb") as f:   # without PIL where it can
            assert (_header_size(f) is not None) == (path.suffix in (".png", ".jpg")), name
    assert image_size(paths["a.png"]) == (53, 37)


def test_depth_gt_nearest_resize_and_invalid_values(tmp_path):
    depth = np.arange(1, 8 * 6 + 1, dtype=np.float32).reshape(6, 8)
    depth[3, 3] = np.nan
    depth[1, 5] = -2.0
    path = tmp_path / "d.pfm"
    write_pfm(path, depth)
    # Halving: view pixel x takes source pixel floor((x + 0.5) * 2) = 2x + 1; crop 1 column.
    t = ImageTransform((8, 6), (4, 3), (1, 0), (3, 3))
    got = read_depth_gt(_view(tmp_path / "unused.png", (8, 6), t, depth_gt_path=path))
    expected = depth[1::2, 1::2][:, 1:4]
    expected = np.where(np.isfinite(expected) & (expected > 0), expected, 0)
    assert got.dtype == np.float32 and got.shape == (3, 3)
    np.testing.assert_array_equal(got, expected)
    assert got[1, 0] == 0 and got[0, 1] == 0  # the NaN and the negative depth


def test_depth_gt_absent_or_wrong_size(tmp_path):
    assert read_depth_gt(_view(tmp_path / "x.png", (8, 6))) is None
    path = tmp_path / "d.pfm"
    write_pfm(path, np.ones((5, 5), np.float32))
    with pytest.raises(ValueError, match=r"d\.pfm: depth map is 5x5"):
        read_depth_gt(_view(tmp_path / "x.png", (8, 6), depth_gt_path=path))
