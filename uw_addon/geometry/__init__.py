"""Geometry shared by the stages: cameras, rasterisation, mesh helpers (numpy only)."""
