"""selfgeom.models."""
