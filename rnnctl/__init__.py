"""rnnctl: robust recurrent-neural-network compensation for biped trajectory control.

The pieces, in the order data flows through them:

    biped       BipedModel: Table 1 robot, M, C thd, G in closed form          (Eq. 1)
    plant       the discrete plant                                             (Eq. 10-11)
    controller  computed-torque PD and the error filter r(k)                   (Eq. 12-16)
    compensator RNNCompensator: RTRL sensitivities, conic-sector training law  (Eq. 6-8, 20-23)
    faults      friction, mass and nonlinear faults and more, as data          (Eq. 35-36)
    trajectory  reference trajectories theta_d(t)
    rollout     simulate(): batched closed loop in the paper's Steps 1-6
    metrics     MSE per segment, first-20-step MSE, recovery time, CVaR
"""
from .biped import BipedModel
from .compensator import RNNCompensator
from .controller import ComputedTorquePD, check_jury, gains_from_frequency
from .faults import (ActuatorLoss, FaultSet, Friction, MassFault, NonlinearFault, SensorFault, TorqueBias,
                     make_fault)
from .plant import BipedPlant, plant_step
from .rollout import RolloutResult, simulate
from .trajectory import FileTrajectory, GaitTrajectory, HoldTrajectory, Trajectory

__all__ = [
    "ActuatorLoss", "BipedModel", "BipedPlant", "ComputedTorquePD", "FaultSet", "FileTrajectory", "Friction",
    "GaitTrajectory", "HoldTrajectory", "MassFault", "NonlinearFault", "RNNCompensator", "RolloutResult",
    "SensorFault", "TorqueBias", "Trajectory", "check_jury", "gains_from_frequency", "make_fault",
    "plant_step", "simulate",
]
__version__ = "0.1.0"
