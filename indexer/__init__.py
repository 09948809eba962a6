"""agloc.indexer — ALS ingest, CRS handling, tiling, the synthetic city and the geo-tagged store."""
