"""Crazyflie quadrotor: MJX (or analytic) plant, nominal-model SE(3) / L1 controller, ellipse tasks."""
from .params import NOMINAL, PARAM_SPACE, can_hover, hover_speed, resample_flyable
from .system import QuadrotorSystem, QuadState, StepLog, make_system
from .trajectory import EllipseTask, fixed_test_tasks, make_task, reference, sample_task

__all__ = [
    "NOMINAL", "PARAM_SPACE", "can_hover", "hover_speed", "resample_flyable",
    "QuadrotorSystem", "QuadState", "StepLog", "make_system",
    "EllipseTask", "fixed_test_tasks", "make_task", "reference", "sample_task",
]
