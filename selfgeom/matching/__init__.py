"""selfgeom.matching."""
