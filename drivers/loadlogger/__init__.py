"""loadlogger backends."""
