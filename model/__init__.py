"""agloc.model — the method of the paper: preprocessing contract, network, training, re-ranking, metrics.

Imports flow one way: ``service -> indexer -> model``; nothing here imports ``indexer``, ``synth`` or ``service``.
"""
