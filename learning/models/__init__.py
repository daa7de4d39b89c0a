"""Policies and the encoders they share: VisTA, Diffusion Policy, and the registry that names them."""

from __future__ import annotations

from polyumi.learning.models.base import MODALITIES, PolicyModel, count_parameters, mask_inputs
from polyumi.learning.models.dp import DiffusionPolicy, DPConfig
from polyumi.learning.models.encoders import AudioCNN, ResNet18, StateMLP
from polyumi.learning.models.registry import (
    POLICIES,
    PolicySpec,
    build_policy,
    config_for,
    config_from_dict,
    config_to_dict,
)
from polyumi.learning.models.vista import Vista, VistaConfig

__all__ = [
    "MODALITIES",
    "POLICIES",
    "AudioCNN",
    "DPConfig",
    "DiffusionPolicy",
    "PolicyModel",
    "PolicySpec",
    "ResNet18",
    "StateMLP",
    "Vista",
    "VistaConfig",
    "build_policy",
    "config_for",
    "config_from_dict",
    "config_to_dict",
    "count_parameters",
    "mask_inputs",
]
