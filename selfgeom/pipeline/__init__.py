"""selfgeom.pipeline."""
