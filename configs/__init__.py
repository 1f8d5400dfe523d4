"""Every default number of the paper, named as the paper names it.

`DetectConfig` is Alg. 1, `RegionConfig` Alg. 2.  Later algorithms (gate, rounds, model)
get their own dataclass here.  Values that are ours rather than the paper's say so.
"""
from .detection import DetectConfig, RegionConfig

__all__ = ["DetectConfig", "RegionConfig"]
