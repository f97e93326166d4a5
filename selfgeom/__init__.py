"""selfgeom: Self-Geometry test-time adaptation of multi-view 3D foundation models.

Importing the package has no side effects; subpackages are imported on demand.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
