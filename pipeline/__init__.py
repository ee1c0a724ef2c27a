"""d2hc pipeline: scenes, files, zarr stores, Dask orchestration and the command line.

The only package that touches files, Dask or the CLI; ``model``, ``fusion`` and ``tiling`` stay
pure array code.
"""
