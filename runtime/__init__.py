"""Estimator pipeline, configuration and the on-robot service."""
