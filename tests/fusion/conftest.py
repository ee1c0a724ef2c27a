"""Fixtures of the fusion tests."""

from __future__ import annotations

import pytest

from analytic_scene import AnalyticScene, build_scene


@pytest.fixture(scope="session")
def analytic_scene() -> AnalyticScene:
    """The exact ground-plane-and-boxes scene of ``analytic_scene.py``, five views."""
    return build_scene()
