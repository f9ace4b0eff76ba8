"""Simulator: robots, paths and sensor models that emit the bytes real devices emit."""
