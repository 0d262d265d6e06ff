"""OneBEV model in plain PyTorch: VMamba-T backbone, Mamba View Transformation, BEV head, focal loss."""

from onebev_model.model import OneBEV, build_model
from onebev_model.model_config import ModelConfig, list_presets
from onebev_model.pretrained import load_pretrained_backbone

__all__ = ["ModelConfig", "OneBEV", "build_model", "list_presets", "load_pretrained_backbone"]
