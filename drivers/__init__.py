"""Device contracts (`drivers.base`), errors, reading types, the rig description, and the backends per device kind."""
