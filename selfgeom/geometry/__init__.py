"""Geometry core: pure-torch, batched camera and rotation maths.

Modules (import them directly; this package re-exports nothing so importing it stays cheap):

- :mod:`~selfgeom.geometry.camera`: poses, projection / unprojection, pixel grids, intrinsics
  scaling; states the package-wide conventions (OpenCV axes, ``cam_from_world``, centre-origin
  pixels, z-depth).
- :mod:`~selfgeom.geometry.epipolar`: essential / fundamental matrices, epipolar lines, Sampson
  and symmetric epipolar distances, pixel reprojection.
- :mod:`~selfgeom.geometry.so3`: geodesic angle, quaternions (``quat_xyzw`` / ``quat_wxyz``),
  axis-angle, 6D and 9D (SVD) parametrisations.
- :mod:`~selfgeom.geometry.conventions`: VGGT, pi3, DA3, COLMAP, OpenGL, Strecha and Middlebury
  camera conventions to and from selfgeom's.
- :mod:`~selfgeom.geometry.sim3`: Umeyama Sim(3) and the DA3 benchmark's RANSAC variant.
- :mod:`~selfgeom.geometry.checks`: shape checks raising :class:`~selfgeom.errors.ShapeError`.
"""
