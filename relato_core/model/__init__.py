"""relato_core.model."""
