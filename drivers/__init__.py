"""Device drivers: bytes to typed measurement records and back (floor 1)."""
