"""selfgeom.schemas."""
