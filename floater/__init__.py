"""floater package."""
