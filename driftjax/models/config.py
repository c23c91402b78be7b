"""Model configuration and named size presets.

A :class:`ModelConfig` fully determines the parameter tree's shapes and the compute dtype.
Parameters are always float32; ``dtype`` only sets the dtype of activations and matmuls
(openpi's convention: bf16 compute with fp32 master weights).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

DTYPES = ("float32", "bfloat16")

# Gemma's (PaliGemma's) SentencePiece vocabulary, the size of openpi's embedding table.
PALIGEMMA_VOCAB_SIZE = 257_152


# (min_period, max_period) of the time inputs' sine-cosine embedding, in units of flow time.
# pi0.5's reaches down to 0.004 (slopes up to ~1,600 per unit time); the smooth one to 1.
TIME_EMBEDDINGS = {"pi05": (4e-3, 4.0), "smooth": (1.0, 100.0)}


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Sizes of the three towers and the action interface.

    Backbone (prefix) and action expert (suffix) share depth and the attention head layout
    (``num_heads``, ``num_kv_heads``, ``head_dim``): they run one attention per layer.
    """

    name: str = "custom"
    # Gemma backbone (expert 0, prefix tokens).
    vocab_size: int = PALIGEMMA_VOCAB_SIZE
    width: int = 2048
    depth: int = 18
    mlp_dim: int = 16_384
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256
    # Action expert (expert 1, suffix tokens).
    expert_width: int = 1024
    expert_mlp_dim: int = 4096
    # SigLIP-style ViT.
    vit_width: int = 1152
    vit_depth: int = 27
    vit_mlp_dim: int = 4304
    vit_num_heads: int = 16
    patch_size: int = 14
    image_size: int = 224
    num_cameras: int = 2
    # Action interface.
    action_dim: int = 32
    action_horizon: int = 10
    max_token_len: int = 200
    # Compute.
    dtype: str = "float32"
    remat: bool = True  # rematerialize each decoder / ViT layer in the backward pass
    # Layers always run through lax.scan (one compiled layer however deep the model);
    # unrolling the scan helps only very shallow CPU models, whose while-loops compile slowly.
    unroll_layers: bool = False
    # Drift head: actions = noise - F(noise, t=1) ("residual", the exact 1-step Euler map of
    # the flow parameterization) or actions = F(noise, t=1) ("direct").
    drift_parameterization: str = "residual"
    # Sine-cosine embedding of the flow-family time inputs (TIME_EMBEDDINGS: its period
    # range). "pi05" is openpi's; "smooth" has no steep features, which MeanFlow needs: its
    # target differentiates the network through its time inputs (docs/model.md).
    time_embedding: str = "pi05"

    def __post_init__(self):
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")
        if self.drift_parameterization not in ("residual", "direct"):
            raise ValueError(
                f"drift_parameterization must be 'residual' or 'direct', got {self.drift_parameterization!r}"
            )
        if self.time_embedding not in TIME_EMBEDDINGS:
            raise ValueError(f"time_embedding must be one of {sorted(TIME_EMBEDDINGS)}, got {self.time_embedding!r}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"num_heads={self.num_heads} not divisible by num_kv_heads={self.num_kv_heads}")
        if self.head_dim % 2:
            raise ValueError(f"head_dim must be even for RoPE, got {self.head_dim}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size={self.image_size} not divisible by patch_size={self.patch_size}")
        if self.vit_width % self.vit_num_heads:
            raise ValueError(f"vit_width={self.vit_width} not divisible by vit_num_heads={self.vit_num_heads}")
        if self.expert_width % 2 or self.width % 2:
            raise ValueError("widths must be even (sin-cos time embedding)")

    @property
    def compute_dtype(self):
        return jnp.dtype(self.dtype)

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def prefix_len(self) -> int:
        """Prefix length: every camera's image tokens, then the text tokens."""
        return self.num_cameras * self.tokens_per_image + self.max_token_len

    def replace(self, **overrides) -> "ModelConfig":
        return dataclasses.replace(self, **overrides)


_PRESETS = {
    # CPU tests and CI: a train step in seconds.
    "tiny": ModelConfig(
        name="tiny",
        vocab_size=264,  # the built-in byte tokenizer's 259 ids, rounded up
        width=32,
        depth=2,
        mlp_dim=64,
        num_heads=2,
        num_kv_heads=1,
        head_dim=16,
        expert_width=16,
        expert_mlp_dim=32,
        vit_width=32,
        vit_depth=2,
        vit_mlp_dim=64,
        vit_num_heads=2,
        patch_size=8,
        image_size=32,
        num_cameras=2,
        action_horizon=10,
        max_token_len=64,  # room for a byte-level prompt with a discretized 8-dim state
        remat=False,
        unroll_layers=True,
    ),
    # Tens of millions of parameters: GPU experiments from scratch.
    "small": ModelConfig(
        name="small",
        vocab_size=264,
        width=512,
        depth=8,
        mlp_dim=2048,
        num_heads=8,
        num_kv_heads=1,
        head_dim=64,
        expert_width=256,
        expert_mlp_dim=1024,
        vit_width=384,
        vit_depth=6,
        vit_mlp_dim=1536,
        vit_num_heads=6,
        patch_size=16,
        image_size=224,
        num_cameras=2,
        action_horizon=10,
        max_token_len=128,  # byte-level prompt + discretized state
    ),
    # pi0.5 as published in openpi: So400m/14 + Gemma-2B + Gemma-300M expert (~3.35B).
    "pi05": ModelConfig(name="pi05", action_horizon=10, max_token_len=200, dtype="bfloat16"),
    # The openpi parity fixture (../shared/openpi_parity): openpi's "dummy" Gemma for both
    # experts, full So400m vision, three cameras.
    "openpi_dummy": ModelConfig(
        name="openpi_dummy",
        width=64,
        depth=4,
        mlp_dim=128,
        num_heads=8,
        num_kv_heads=1,
        head_dim=16,
        expert_width=64,
        expert_mlp_dim=128,
        num_cameras=3,
        action_horizon=10,
        max_token_len=48,
        remat=False,
    ),
}

PRESETS = tuple(_PRESETS)


def get_preset(name: str, **overrides) -> ModelConfig:
    """Returns the named preset ("tiny", "small", "pi05", "openpi_dummy") with overrides."""
    if name not in _PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {PRESETS}")
    cfg = _PRESETS[name]
    unknown = set(overrides) - {f.name for f in dataclasses.fields(ModelConfig)}
    if unknown:
        raise ValueError(f"unknown ModelConfig fields {sorted(unknown)}")
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


# Fields added after checkpoints were first written, with the value every checkpoint that
# lacks them was trained with (a plain dataclass default could change and load them wrong).
_FIELDS_BEFORE_THEY_EXISTED = {"time_embedding": "pi05"}


def saved_model_fields(saved: dict) -> dict:
    """A checkpoint's saved ModelConfig fields, completed with the values of fields it predates."""
    return {**_FIELDS_BEFORE_THEY_EXISTED, **saved}


# Fields that change how the parameters are computed with, not what they compute: a run may
# resume or start from a checkpoint with other values of these.
COMPUTE_ONLY_FIELDS = ("name", "dtype", "remat", "unroll_layers")


def model_differences(saved: dict, config: ModelConfig) -> dict[str, tuple]:
    """{field: (checkpoint's value, config's value)} for every field, other than the
    compute-only ones, in which a checkpoint's saved ModelConfig and ``config`` differ."""
    saved = saved_model_fields(saved)
    return {k: (saved.get(k), v) for k, v in dataclasses.asdict(config).items()
            if k not in COMPUTE_ONLY_FIELDS and saved.get(k) != v}
