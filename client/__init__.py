"""flexinv.client."""
