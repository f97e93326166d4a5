"""selfgeom.eval."""
