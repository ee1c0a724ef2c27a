"""The stages of ``d2hc run``, one module each, and their registry.

- ``spec``: what a stage declares (``Stage``: name, keys, fingerprinted config, upstream
  stages, outputs, ``plan`` / ``task`` / ``verify``) and the ``Registry`` that orders them into
  a graph (what a change or ``--restart-from`` clears). A leaf: the run store, ``d2hc status``
  and the report are handed a registry and import no stage.
- ``registry``: ``REGISTRY``, the stages in run order.
- ``infer``, ``filter``, ``tile``, ``fuse``, ``merge``, ``dsm``, ``ortho``, ``report``: one
  stage each (``rasters``: what dsm and ortho share).
- ``records``: ``RunContext``, ``Task``, ``TaskReport``, ``PlanContext``; ``worker``: the
  per-process caches and the frame of a task with one key.

The stage modules hold no numerics of their own: they read inputs, call ``fusion`` and
``tiling``, and write their outputs. The driver (``pipeline.runner.driver``) runs them all
with one loop. This package's ``__init__`` imports nothing, so that importing ``spec`` does
not import the stages.
"""
