"""relato_core.baselines."""
