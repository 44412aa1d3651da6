"""relato_core.model: the ReLaTo network, its losses and the numpy estimator."""

from relato_core.model.inference import NetworkEstimate, NetworkEstimator, load_network
from relato_core.model.losses import total_loss
from relato_core.model.network import ReLaTo

__all__ = ['ReLaTo', 'total_loss', 'NetworkEstimate', 'NetworkEstimator', 'load_network']
