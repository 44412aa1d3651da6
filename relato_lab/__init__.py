"""relato_lab: everything offline, on top of relato_core (and relato_ros for replay).

Training (``train``, ``losses``, ``checkpoints``), evaluation and the benchmark (``evaluate``,
``benchmark``, ``scoring``), the method registry (``methods``) and its ``peers``, the datasets
and bag tools (``data``: KITTI, pairs, augmentation, simulator, kitti2bag) and the ``relato``
command line (``cli``). Nothing in relato_core or relato_ros's node imports it.
"""

__all__: list[str] = []
