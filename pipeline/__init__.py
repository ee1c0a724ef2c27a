"""d2hc pipeline: scenes, files, zarr stores, Dask orchestration and the command line.

The only package that touches files, Dask or the CLI; ``model``, ``fusion`` and ``tiling`` stay
pure array code. ``d2hc run``'s stages are ``pipeline.stages`` (one module each, listed by
``pipeline.stages.registry``), run by ``pipeline.runner`` (the driver's loop, executors,
clusters) into the run folder of ``pipeline.store`` and ``pipeline.run_folder``. What a run
reads is ``pipeline.scene`` (the scene model, its readers, view selection and sizing).
"""
