"""relato_core.geometry."""
