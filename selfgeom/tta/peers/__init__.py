"""Peer TTA objectives run in the same loop as Self-Geometry: Free-Geometry and TCO (GT-free).

Each peer is a package that owns its settings and ``TTAConfig`` presets (``<peer>/config.py``, which
imports nothing from :mod:`selfgeom.tta`) and its :class:`~selfgeom.tta.objectives.Objective`
(``<peer>/objective.py``): :mod:`~selfgeom.tta.peers.free_geometry`, :mod:`~selfgeom.tta.peers.tco`.
"""
