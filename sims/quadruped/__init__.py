"""Go1-class quadruped in MJX with a behaviour-conditioned (walk-these-ways-style) gait controller."""
from .gait import GAIT_NAMES, GAITS, CtrlState, Obs, Tuning, controller, pd_torque, snap_gait
from .system import (NOMINAL_PARAMS, PARAM_SPACE, QuadrupedState, QuadrupedSystem, StepLog, fixed_test_tasks,
                     make_system)

__all__ = [
    "GAIT_NAMES", "GAITS", "CtrlState", "Obs", "Tuning", "controller", "pd_torque", "snap_gait",
    "NOMINAL_PARAMS", "PARAM_SPACE", "QuadrupedState", "QuadrupedSystem", "StepLog", "fixed_test_tasks",
    "make_system",
]
