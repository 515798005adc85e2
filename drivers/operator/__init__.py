"""operator backends."""
