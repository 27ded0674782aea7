"""Dataset readers: Argoverse 2 adapters in ``vmn.datasets.av2``."""
