"""robot backends."""
