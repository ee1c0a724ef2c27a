"""File formats: PFM, MVSNet cam files and pair lists, PLY helpers."""
