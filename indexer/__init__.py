"""agloc.indexer — ALS ingest, CRS handling, tiling, rasters, indexing and the geo-tagged store.

Imports flow one way: ``service -> indexer -> model``; nothing here imports ``service`` or ``synth``.
"""
