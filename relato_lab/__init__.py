"""relato_core.engine."""
