"""The paper's comparison methods, each an Adapter (see ``occam_jax.adapters``).

Each method's factory lives in its module under the module's name (``reptile.reptile``), so the
package does not re-export the factories (that would shadow the modules).
"""
from occam_jax.baselines.reptile import ReptileAdapter, ReptileConfig, ReptileModel, make_reptile_train
from occam_jax.baselines.lkgp import LKGPAdapter, LKGPConfig
from occam_jax.baselines.fpacoh import FPACOHAdapter, FPACOHConfig, FPACOHModel, make_fpacoh_train
