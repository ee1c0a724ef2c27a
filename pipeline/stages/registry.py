"""The stages of ``d2hc run`` in run order: the one list the driver, the run store, ``d2hc
status``, ``--restart-from`` and the report read.

A new product is one module (``pipeline/stages/<name>.py`` declaring a ``Stage``) and one line
here, or, from outside d2hc, one call: ``REGISTRY.register(stage, before="report")``.
"""

from __future__ import annotations

from pipeline.stages import dsm, fuse, infer, merge, ortho, report, tile
from pipeline.stages import filter as view_filter
from pipeline.stages.spec import Registry

REGISTRY = Registry([
    infer.STAGE,
    view_filter.STAGE,
    tile.STAGE,
    fuse.STAGE,
    merge.STAGE,
    dsm.STAGE,
    ortho.STAGE,
    report.STAGE,
])

__all__ = ["REGISTRY"]
