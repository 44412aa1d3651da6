"""relato_core.model: the ReLaTo network and the numpy estimator (losses: relato_lab.losses)."""

from relato_core.model.inference import NetworkEstimate, NetworkEstimator, load_network
from relato_core.model.network import ReLaTo

__all__ = ['ReLaTo', 'NetworkEstimate', 'NetworkEstimator', 'load_network']
