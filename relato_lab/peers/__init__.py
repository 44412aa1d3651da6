"""relato_lab.peers: the peers, each one file implementing the one registration protocol.

``register(source, target, initial_guess=None) -> RegistrationResult``; the heavy libraries
(open3d, small_gicp, kiss_icp, kiss_matcher) load only when a peer is built. The registry of
every method, ours included, is :data:`relato_lab.methods.METHODS`.
"""

from relato_lab.peers.base import PairRegistrar, as_xyz, inlier_score

__all__ = ['PairRegistrar', 'as_xyz', 'inlier_score']
