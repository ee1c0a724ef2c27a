"""COLMAP dense workspace export: the array format and a real ``pycolmap.stereo_fusion`` run."""

from __future__ import annotations

import numpy as np
import pycolmap
import torch

from fusion.normals import normals_from_depth
from pipeline.colmap_workspace import read_colmap_array, write_colmap_array, write_dense_workspace
from pipeline.scene import View

WIDTH, HEIGHT = 64, 48
K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
PLANE_N = np.array([0.0, np.sin(0.7), np.cos(0.7)])      # tilted 40 degrees about x
PLANE_D = -10.0                                           # n . X = -10 (camera z towards it)


def test_array_format_is_column_major_with_a_text_header(tmp_path):
    array = np.arange(4 * 3 * 2, dtype=np.float32).reshape(3, 4, 2)   # (H, W, C)
    write_colmap_array(tmp_path / "a.bin", array)
    raw = (tmp_path / "a.bin").read_bytes()
    assert raw.startswith(b"4&3&2&")
    values = np.frombuffer(raw[len(b"4&3&2&"):], dtype="<f4")
    width, height = 4, 3
    for row, col, ch in [(0, 0, 0), (2, 1, 0), (1, 3, 1)]:
        assert values[ch * width * height + row * width + col] == array[row, col, ch]
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "a.bin"), array)
    write_colmap_array(tmp_path / "d.bin", array[..., 0])
    assert (tmp_path / "d.bin").read_bytes().startswith(b"4&3&1&")
    assert read_colmap_array(tmp_path / "d.bin").shape == (3, 4)


def camera(x: float, y: float) -> np.ndarray:
    """cam_from_world of a camera at (x, y, 0) with the world's axes (looking along +z)."""
    out = np.eye(4)
    out[:3, 3] = [-x, -y, 0.0]
    return out


def plane_depth(T: np.ndarray) -> np.ndarray:
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    rays = np.linalg.inv(K) @ np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)])
    centre = -T[:3, :3].T @ T[:3, 3]
    n_cam = T[:3, :3] @ PLANE_N
    return ((-PLANE_D - PLANE_N @ centre) / (n_cam @ rays)).reshape(HEIGHT, WIDTH)


def test_stereo_fusion_puts_points_where_we_backproject(tmp_path):
    poses = [camera(x, y) for x, y in [(0, 0), (0.8, 0), (-0.8, 0.2), (0.1, 0.8), (0, -0.8)]]
    views = [View(name=f"{i:08d}", image_path=tmp_path / f"{i}.png", width=WIDTH, height=HEIGHT,
                  K=K, cam_from_world=T) for i, T in enumerate(poses)]
    depths = [plane_depth(T).astype(np.float32) for T in poses]
    normals = [normals_from_depth(torch.from_numpy(d), K).numpy() for d in depths]
    images = [np.full((HEIGHT, WIDTH, 3), 40 * i, np.uint8) for i in range(len(views))]
    workspace = write_dense_workspace(tmp_path / "ws", views, depths, normals, images)
    assert (workspace / "stereo" / "fusion.cfg").read_text().split() == [
        f"{i:08d}.png" for i in range(5)]
    rec = pycolmap.Reconstruction(str(workspace / "sparse"))
    assert rec.num_reg_images() == 5 and rec.num_points3D() > 100

    out = tmp_path / "fused.ply"
    pycolmap.stereo_fusion(str(out), str(workspace), input_type="geometric", output_type="ply")
    from pipeline.io.ply import read_ply
    points = read_ply(out).points
    assert len(points) > 0.25 * WIDTH * HEIGHT     # about 5 pixels merge into each point
    # The plane is tilted, so a half-pixel shift of the rays (COLMAP's +0.5 pixel centres
    # applied to our K) puts them 0.07 m off it (checked by hand).
    off_plane = np.abs(points @ PLANE_N + PLANE_D)
    assert np.percentile(off_plane, 99) < 1e-3
