"""hsurf package."""
