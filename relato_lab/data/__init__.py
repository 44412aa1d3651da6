"""relato_lab.data: KITTI readers, training pairs, augmentation, the simulator, kitti2bag."""

__all__: list[str] = []
