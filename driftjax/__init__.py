"""driftjax: one-step VLA policies trained with Per-Dimension Temporal Drifting, in JAX."""

from driftjax.drifting import drift_field, pdtd_loss

__all__ = ["pdtd_loss", "drift_field"]
__version__ = "0.1.0"
