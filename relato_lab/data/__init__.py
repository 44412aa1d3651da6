"""relato_core.data."""
