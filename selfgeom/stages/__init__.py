"""selfgeom.stages."""
