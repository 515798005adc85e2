"""sim backends."""
