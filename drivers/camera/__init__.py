"""camera backends."""
