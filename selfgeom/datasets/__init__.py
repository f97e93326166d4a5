"""selfgeom.datasets."""
