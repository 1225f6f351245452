"""occam-jax: online controller-gain adaptation with meta-learned models (OCCAM), in JAX."""
from occam_jax import cpu_linalg

cpu_linalg.install_if_needed()  # before anything is lowered: jaxlib 0.10's batched LAPACK hangs on several CPU devices
from occam_jax.adapt import AdaptConfig, Observation, adapt_gains, init_adapt_state, propose_gains
from occam_jax.adapters import AdaptInfo, context_only, no_meta, nominal, occam
from occam_jax.checkpoint import load_model, save_model
from occam_jax.filter import Belief
from occam_jax.model import ModelConfig, OccamModel
from occam_jax.search import SearchConfig
from occam_jax.system import Context, Segment, System

__all__ = [
    "AdaptConfig", "AdaptInfo", "Belief", "Context", "ModelConfig", "Observation", "OccamModel", "SearchConfig",
    "Segment", "System", "adapt_gains", "context_only", "init_adapt_state", "load_model", "no_meta", "nominal",
    "occam", "propose_gains", "save_model",
]
