"""flexinv.service."""
