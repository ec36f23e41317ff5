"""Regions of road: each region's C(k) history and the measurements waiting for it."""
