"""Network models (Flax Linen)."""

from ds_pmnet_jax.models.ds_pmnet import DSPMNet, DSPMNetConfig
from ds_pmnet_jax.models.patchmatchnet import (
    PatchmatchNet,
    PatchmatchNetConfig,
    params_from_state_dict,
    state_dict_from_params,
)

__all__ = ["DSPMNet", "DSPMNetConfig", "PatchmatchNet", "PatchmatchNetConfig", "build_model", "params_from_state_dict",
           "state_dict_from_params"]


def build_model(config):
    """The Flax module a model config describes (``DSPMNetConfig`` or ``PatchmatchNetConfig``)."""
    if isinstance(config, DSPMNetConfig):
        return DSPMNet(config)
    if isinstance(config, PatchmatchNetConfig):
        return PatchmatchNet(config)
    raise ValueError(f"no model for config type {type(config).__name__}")
