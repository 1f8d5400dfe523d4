"""Every default number of the paper, named as the paper names it.

`DetectConfig` is Alg. 1, `RegionConfig` Alg. 2, `configs.model` the MeshFIM tokenizer, data,
network and training.  Values that are ours rather than the paper's say so.
"""
from .detection import DetectConfig, RegionConfig
from .repair import BatchConfig, GateConfig, RoundsConfig, SamplingConfig
from .model import DataConfig, ModelConfig, TokenizerConfig, TrainConfig, load_preset

__all__ = ["DetectConfig", "RegionConfig", "DataConfig", "ModelConfig", "TokenizerConfig",
           "TrainConfig", "load_preset", "BatchConfig", "GateConfig", "RoundsConfig",
           "SamplingConfig"]
