"""Importers that turn public data sets into relpose arrays, recordings and fleet configs."""
