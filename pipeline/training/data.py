"""Where training scenes come from: a growing cache of synthetic scenes, plus scene folders."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from pipeline.io.atomic import atomic_folder, remove_leftovers, write_text_atomic
from pipeline.scene.readers import read_scene
from pipeline.scene import Scene
from pipeline.training.config import SceneFolders, SynthData

log = logging.getLogger(__name__)


def synth_scene(cache_dir: Path, seed: int, views: int, size: tuple[int, int],
                config_path: str | None) -> Scene:
    """The synthetic scene of ``seed`` under ``cache_dir`` (generated once, then reused)."""
    from pipeline.synth import load_synth_config, synthesize_scene

    folder = cache_dir / f"synth_{seed:06d}_{views}v_{size[0]}x{size[1]}"
    done = folder / "synth_done.json"
    if not done.is_file():      # absent, or a half-written scene of an older version: replaced
        log.info("generating synthetic scene seed %d (%d views, %dx%d)", seed, views, *size)
        cache_dir.mkdir(parents=True, exist_ok=True)
        remove_leftovers(folder)   # of an interrupted run (one trainer per cache)
        with atomic_folder(folder) as tmp:
            synthesize_scene(tmp, views, size=size, seed=seed,
                             config=load_synth_config(config_path))
            write_text_atomic(tmp / done.name,
                              json.dumps({"seed": seed, "views": views, "size": list(size)}))
    return read_scene(folder)


def folder_scenes(folders: SceneFolders, purpose: str = "training") -> list[Scene]:
    """Scenes listed in the config: each root, or each name of ``list_file`` under each root;
    ValueError naming those without ground-truth depth (``purpose`` says which list)."""
    scenes = []
    for root in map(Path, folders.roots):
        if folders.list_file:
            listing = root / folders.list_file
            if not listing.is_file():
                raise FileNotFoundError(f"{purpose} folders.list_file: {listing} does not exist")
            names = [ln.strip() for ln in listing.read_text().splitlines() if ln.strip()]
            scenes.extend(read_scene(root / name) for name in names)
        else:
            scenes.append(read_scene(root))
    missing = [s.root for s in scenes if not any(v.depth_gt_path for v in s.views)]
    if missing:
        raise ValueError(f"{purpose} scenes without ground-truth depth: {[str(m) for m in missing[:3]]}"
                         "; expected depth maps (BlendedMVS rendered_depth_maps/ or depths/)")
    return scenes


def synth_seeds(data: SynthData, step: int) -> list[int]:
    """Seeds of the synthetic scenes in use at ``step`` (the pool grows during training)."""
    count = min(data.num_scenes, data.initial_scenes + step // max(data.new_scene_every_steps, 1))
    return [data.first_seed + k for k in range(count)]
