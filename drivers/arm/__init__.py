"""arm backends."""
