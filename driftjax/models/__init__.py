"""driftjax.models: the pi0.5-architecture VLA with drift, flow, MeanFlow and SnapFlow heads.

Everything is a pure function of a params pytree laid out like openpi's (see docs/model.md).
"""

from driftjax.models import interop, tokenizer
from driftjax.models.config import PRESETS, TIME_EMBEDDINGS, ModelConfig, get_preset, saved_model_fields
from driftjax.models.interop import params_from_openpi, params_to_openpi
from driftjax.models.policy import (
    METHODS,
    Observation,
    PrefixCache,
    backbone_mask,
    backbone_params,
    check_observation,
    convert_params,
    embed_prefix,
    embed_suffix,
    encode_prefix,
    expert_apply,
    generate_chunk,
    generate_siblings,
    init_action_expert,
    init_params,
    is_backbone_path,
    joint_forward,
    make_attn_mask,
    param_count,
    prefix_from_tokens,
    reinit_action_expert,
    sample_actions,
    sample_from_cache,
    time_condition,
    velocity,
)
from driftjax.models.tokenizer import tokenize_prompt

__all__ = [
    "METHODS",
    "PRESETS",
    "ModelConfig",
    "Observation",
    "PrefixCache",
    "TIME_EMBEDDINGS",
    "backbone_mask",
    "backbone_params",
    "check_observation",
    "convert_params",
    "embed_prefix",
    "embed_suffix",
    "encode_prefix",
    "expert_apply",
    "generate_chunk",
    "generate_siblings",
    "get_preset",
    "init_action_expert",
    "init_params",
    "interop",
    "is_backbone_path",
    "joint_forward",
    "make_attn_mask",
    "param_count",
    "params_from_openpi",
    "params_to_openpi",
    "prefix_from_tokens",
    "reinit_action_expert",
    "sample_actions",
    "sample_from_cache",
    "saved_model_fields",
    "time_condition",
    "tokenize_prompt",
    "tokenizer",
    "velocity",
]
