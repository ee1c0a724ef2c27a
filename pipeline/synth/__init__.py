"""Procedural synthetic aerial surveys with exact ground truth (``d2hc synth``).

``synthesize_scene`` writes a BlendedMVS-layout scene; ``make_scene`` + ``render_views`` render
views in memory (training samples). Ranges of everything drawn live in ``SynthConfig``.
"""

from pipeline.synth.config import SceneParams, SynthConfig, load_synth_config
from pipeline.synth.flight import Camera
from pipeline.synth.render import RenderedView, RenderedViews, render_view, render_views
from pipeline.synth.world import World
from pipeline.synth.writer import SynthScene, make_scene, synthesize_scene

__all__ = ["Camera", "RenderedView", "RenderedViews", "SceneParams", "SynthConfig", "SynthScene",
           "World", "load_synth_config", "make_scene", "render_view", "render_views",
           "synthesize_scene"]
