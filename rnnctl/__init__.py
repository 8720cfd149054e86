"""rnnctl: robust recurrent-neural-network compensation for biped trajectory control.

The pieces, in the order data flows through them:

    biped       BipedModel: Table 1 robot, M, C thd, G in closed form          (Eq. 1)
    plant       the discrete plant                                             (Eq. 10-11)
    controller  computed-torque PD and the error filter r(k)                   (Eq. 12-16)
    compensator RNNCompensator: RTRL sensitivities, conic-sector training law  (Eq. 6-8, 20-23)
    faults      friction, mass and nonlinear faults and more, as data          (Eq. 35-36)
    trajectory  reference trajectories theta_d(t)
    loop        ClosedLoop.step: one step of the batched closed loop (Steps 1-6), LoopState
    rollout     simulate(): the driver (recording, metrics, checkpoints, progress)
    compiled    CompiledStep: the same step compiled by torch.compile (sim.compile); ops:
                its small matrix products, eager and fusable
    metrics     MSE per segment, first-20-step MSE, recovery time, failure labels, groups
    batch       build(cfg): a config's batch of rollouts as objects (compose() gives the cfg)
    app, io     the train_sim.py run and its files; plots, report: figures and sweep reports
"""
from .biped import BipedModel
from .compiled import CompiledStep
from .compensator import RNNCompensator
from .controller import ComputedTorquePD, check_jury, filtered_error, gains_from_frequency
from .faults import (ActuatorLoss, FaultSet, Friction, MassFault, NonlinearFault, SensorFault, TorqueBias,
                     make_fault)
from .loop import ClosedLoop, LoopState, StepSignals
from .plant import BipedPlant, plant_step
from .rollout import RolloutResult, simulate
from .trajectory import FileTrajectory, GaitTrajectory, HoldTrajectory, Trajectory



def build(cfg):
    """The batch of rollouts of a config (see rnnctl.batch.build); imports Hydra only when used."""
    from .batch import build as _build

    return _build(cfg)


def compose(*overrides: str, config_dir: str | None = None):
    """The validated config of train_sim.py with these overrides (see rnnctl.config.compose)."""
    from .config import compose as _compose

    return _compose(*overrides, config_dir=config_dir)


__all__ = [
    "ActuatorLoss", "BipedModel", "BipedPlant", "ClosedLoop", "CompiledStep", "ComputedTorquePD", "FaultSet", "FileTrajectory",
    "Friction", "GaitTrajectory", "HoldTrajectory", "LoopState", "MassFault", "NonlinearFault", "RNNCompensator",
    "RolloutResult", "SensorFault", "StepSignals", "TorqueBias", "Trajectory", "build", "check_jury", "compose",
    "filtered_error", "gains_from_frequency", "make_fault", "plant_step", "simulate",
]
__version__ = "0.1.0"
