"""Synthetic paired aerial–ground data: the project's tools that make what real data cannot give here.

- :mod:`synth.city` — the procedural city simulator (``agloc synth``): plan → meshes → ray-cast ALS
  files (LAZ) + ground LiDAR scans with true poses.
- :mod:`synth.dataset` — the data-set writer (``agloc dataset``): synthetic cities → the
  CS-Campus3D-layout training / evaluation set that :mod:`model.campus3d` reads.

Imports go one way: ``synth`` may use ``indexer`` and ``model``; neither of them imports ``synth``.
"""
