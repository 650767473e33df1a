"""Model re-implementations; no CLI imports."""
