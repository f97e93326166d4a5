"""selfgeom.tta."""
