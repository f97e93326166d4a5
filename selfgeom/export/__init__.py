"""selfgeom.export."""
