"""Multi-Mono-SF networks in pure PyTorch: ``build_model``, ``load_checkpoint``, ``SceneFlowOutput``."""

from mmsf.models.builder import PRESETS, build_model
from mmsf.models.checkpoint import (
    CheckpointRecord,
    load_checkpoint,
    read_checkpoint,
    read_record,
    save_checkpoint,
)
from mmsf.models.outputs import SceneFlowOutput

__all__ = [
    "CheckpointRecord",
    "PRESETS",
    "SceneFlowOutput",
    "build_model",
    "load_checkpoint",
    "read_checkpoint",
    "read_record",
    "save_checkpoint",
]
