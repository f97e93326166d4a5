"""selfgeom.geometry."""
