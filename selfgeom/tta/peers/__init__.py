"""Peer TTA objectives run in the same loop as Self-Geometry: Free-Geometry and TCO (GT-free).

:mod:`~selfgeom.tta.peers.free_geometry` and :mod:`~selfgeom.tta.peers.tco` implement the
:class:`~selfgeom.tta.objectives.Objective` protocol; their settings and ``TTAConfig`` presets are
in :mod:`~selfgeom.tta.peers.config`.
"""
