"""YAML presets shipped with d2hc (model variants, pipeline and training defaults)."""

from __future__ import annotations

from pathlib import Path

PRESET_DIR = Path(__file__).resolve().parent


def preset_path(name: str) -> Path:
    """Path of preset ``name`` (with or without ``.yaml``); FileNotFoundError listing the presets."""
    stem = name[:-5] if name.endswith(".yaml") else name
    path = PRESET_DIR / f"{stem}.yaml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in PRESET_DIR.glob("*.yaml")))
        raise FileNotFoundError(f"no preset {name!r} in {PRESET_DIR} (known: {known})")
    return path
