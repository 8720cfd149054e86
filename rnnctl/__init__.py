"""rnnctl: robust recurrent-neural-network compensation for robot trajectory control.

The pieces, in the order data flows through them (one subpackage each):

    robots       the robot: the RobotModel protocol, BipedModel (the paper's biped in closed
                 form, Eq. 1), RigidBodyModel (any tree of hinges and slides; load_mjcf)
    control      plant (Eq. 10-11; MujocoPlant: MuJoCo as the true robot), computed-torque PD and r(k) (Eq. 12-16), the
                 RNNCompensator and its conic-sector training law (Eq. 6-8, 20-23)
    sim          faults (Eq. 35-36), trajectories, ClosedLoop.step (Steps 1-6), simulate()
                 (the driver), CompiledStep (sim.compile), metrics, the thread policy
    experiments  the train_sim.py app: configs, build(cfg), run, files, figures, report
                 (the only part that imports Hydra, OmegaConf and matplotlib)
    ops          small batched linear algebra, eager and fusable (shared by all)
"""
import os as _os

# MKL's conditional numerical reproducibility (CNR), unless the caller chose a mode: the eager
# step's small batched products and Cholesky solves are MKL calls, and by default MKL picks its
# code for the CPU at hand, which rounds differently from one CPU to another; the paper's case
# with the RNN amplifies such last-bit differences into other per-rollout outcomes (on one
# machine, four MKL settings gave four different metrics.json; README, "Reproducibility").
# In CNR mode these calls gave the same bits for every instruction-set branch MKL offers here
# (tests/test_app.py checks a branch other than the default), at no measurable cost. MKL reads
# the setting when it first runs, which in a fresh process is after this.
_os.environ.setdefault("MKL_CBWR", "AUTO")

from .robots import RigidBodyModel, RobotModel, load_mjcf, make_robot
from .robots.biped import BipedModel
from .sim.compiled import CompiledStep
from .control.compensator import RNNCompensator
from .control.controller import ComputedTorquePD, check_jury, filtered_error, gains_from_frequency
from .sim.faults import (ActuatorLoss, FaultSet, Friction, MassFault, NonlinearFault, SensorFault, TorqueBias,
                     make_fault)
from .sim.loop import ClosedLoop, LoopState, StepSignals
from .control.plant import BipedPlant, Plant, plant_step
from .control.mujoco_plant import MujocoPlant
from .sim.rollout import RolloutResult, simulate
from .sim.trajectory import FileTrajectory, GaitTrajectory, HoldTrajectory, Trajectory



def build(cfg):
    """The batch of rollouts of a config (see rnnctl.experiments.batch.build); imports Hydra only when used."""
    from .experiments.batch import build as _build

    return _build(cfg)


def compose(*overrides: str, config_dir: str | None = None):
    """The validated config of train_sim.py with these overrides (see rnnctl.experiments.config.compose)."""
    from .experiments.config import compose as _compose

    return _compose(*overrides, config_dir=config_dir)


__all__ = [
    "ActuatorLoss", "BipedModel", "BipedPlant", "ClosedLoop", "CompiledStep", "ComputedTorquePD", "FaultSet", "FileTrajectory",
    "Friction", "GaitTrajectory", "HoldTrajectory", "LoopState", "MassFault", "MujocoPlant", "NonlinearFault", "Plant", "RNNCompensator",
    "RigidBodyModel", "RobotModel", "RolloutResult", "SensorFault", "StepSignals", "TorqueBias", "Trajectory", "build",
    "check_jury", "compose", "filtered_error", "gains_from_frequency", "load_mjcf", "make_fault", "make_robot",
    "plant_step", "simulate",
]
__version__ = "0.1.0"
