"""rpg: ReconPlusGen, a few unposed photos of an object to a complete, faithful 3D mesh."""

__version__ = "0.1.0"
