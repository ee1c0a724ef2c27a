"""Training samples from scenes with ground-truth depth (synthetic, BlendedMVS, DTU).

A sample is a reference view and N-1 of its best neighbours, cropped to (h, w): the reference
at a random window, each source at the window centred where the reference crop's centre
projects (at its median ground-truth depth), so crops keep their overlap. K is shifted by the
crop origin (integer pixel centres). Depth range = the reference view's [depth_min, depth_max].

Shapes: images (V, 3, h, w) float32 in [0, 1], K (V, 3, 3), cam_from_world (V, 4, 4) float64,
gt_depth (h, w) float32 with 0 = invalid.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from pipeline.image_io import read_depth_gt, read_image
from pipeline.scene import Scene, View


@dataclass(frozen=True)
class Sample:
    images: np.ndarray
    K: np.ndarray
    cam_from_world: np.ndarray
    gt_depth: np.ndarray
    depth_min: float
    depth_max: float


@dataclass(frozen=True)
class SampleSpec:
    """What samples look like."""

    crop_size: tuple[int, int] = (128, 96)
    """(width, height) of every crop; multiples of 4."""
    num_views: int = 3
    """Views per sample, the reference included."""
    neighbor_pool: int = 5
    """Source views are drawn from this many best-ranked neighbours."""
    min_valid_share: float = 0.5
    """Reference crops with less valid ground truth are redrawn (up to a few times)."""
    photometric_jitter: float = 0.1
    """Per view random gain in [1 - j, 1 + j] and gamma in [1 - j/2, 1 + j/2]."""


class SceneSamples:
    """Draws samples from one scene; images and depths are read once and cached."""

    def __init__(self, scene: Scene, spec: SampleSpec):
        self.scene, self.spec = scene, spec
        usable = [i for i, v in enumerate(scene.views)
                  if v.depth_gt_path is not None and v.depth_min and len(v.neighbors) >= spec.num_views - 1
                  and v.width >= spec.crop_size[0] and v.height >= spec.crop_size[1]]
        if not usable:
            raise ValueError(f"scene {scene.root}: no view has ground truth, a depth range, "
                             f"{spec.num_views - 1} neighbours and size >= {spec.crop_size}")
        self.reference_views = usable
        self._image = lru_cache(maxsize=None)(lambda i: read_image(scene.views[i]))
        self._depth = lru_cache(maxsize=None)(lambda i: read_depth_gt(scene.views[i]))

    def draw(self, rng: np.random.Generator) -> Sample:
        spec = self.spec
        w, h = spec.crop_size
        ref_index = int(rng.choice(self.reference_views))
        ref = self.scene.views[ref_index]
        depth = self._depth(ref_index)
        for _ in range(8):
            x0 = int(rng.integers(0, ref.width - w + 1))
            y0 = int(rng.integers(0, ref.height - h + 1))
            crop = depth[y0:y0 + h, x0:x0 + w]
            if (crop > 0).mean() >= spec.min_valid_share:
                break
        pool = [j for j, _ in ref.neighbors[:spec.neighbor_pool]]
        sources = rng.choice(pool, size=spec.num_views - 1, replace=False)
        valid = crop[crop > 0]
        centre_depth = float(np.median(valid)) if valid.size else 0.5 * (ref.depth_min + ref.depth_max)
        images, Ks, Ts = [], [], []
        for index, (vx, vy) in [(ref_index, (x0, y0))] + [
                (int(j), _source_window(ref, self.scene.views[int(j)], x0, y0, w, h, centre_depth))
                for j in sources]:
            view = self.scene.views[index]
            image = self._image(index)[vy:vy + h, vx:vx + w].astype(np.float32) / 255.0
            images.append(_jitter(image, spec.photometric_jitter, rng).transpose(2, 0, 1))
            K = view.K.copy()
            K[0, 2] -= vx
            K[1, 2] -= vy
            Ks.append(K)
            Ts.append(view.cam_from_world)
        return Sample(np.stack(images), np.stack(Ks), np.stack(Ts), crop.astype(np.float32),
                      float(ref.depth_min), float(ref.depth_max))


def _source_window(ref: View, src: View, x0: int, y0: int, w: int, h: int, depth: float
                   ) -> tuple[int, int]:
    """Top-left of the (w, h) window of ``src`` centred on the reference crop's centre."""
    centre = np.array([x0 + (w - 1) / 2, y0 + (h - 1) / 2, 1.0])
    point_cam = np.linalg.solve(ref.K, centre) * depth
    point_world = ref.world_from_cam[:3, :3] @ point_cam + ref.world_from_cam[:3, 3]
    p = src.K @ (src.cam_from_world[:3, :3] @ point_world + src.cam_from_world[:3, 3])
    u, v = (p[:2] / p[2]) if p[2] > 0 else (src.width / 2, src.height / 2)
    sx = int(np.clip(round(u - (w - 1) / 2), 0, src.width - w))
    sy = int(np.clip(round(v - (h - 1) / 2), 0, src.height - h))
    return sx, sy


def _jitter(image: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    if amount <= 0:
        return image
    gain = rng.uniform(1 - amount, 1 + amount)
    gamma = rng.uniform(1 - amount / 2, 1 + amount / 2)
    return np.clip(image ** gamma * gain, 0.0, 1.0)


def collate(samples: list[Sample]) -> dict[str, np.ndarray]:
    """Stack samples into batch arrays (B, ...)."""
    return {
        "images": np.stack([s.images for s in samples]),
        "K": np.stack([s.K for s in samples]),
        "cam_from_world": np.stack([s.cam_from_world for s in samples]),
        "gt_depth": np.stack([s.gt_depth for s in samples]),
        "depth_min": np.array([s.depth_min for s in samples]),
        "depth_max": np.array([s.depth_max for s in samples]),
    }
