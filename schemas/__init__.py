"""flexinv.schemas."""
