"""Structured configs: the schema of ``train_sim.py``, registered in Hydra's ConfigStore.

Types are checked by OmegaConf when a config is composed (``sim.steps=abc`` fails there); ranges
and cross-field rules in ``__post_init__``, which runs when :func:`to_app_config` builds the
dataclasses, so a bad value fails before any work with a ConfigError naming the field.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from ..control.compensator import INITS, LAWS
from ..control.controller import JURY_REGION, gains_from_frequency, in_jury_region
from ..sim.faults import FAULT_TYPES, make_fault
from ..sim.rollout import DEFAULT_RECORD, SIGNALS
from ..sim.scan import SCAN_BLOCK, SCAN_UNROLL, check_unroll
from ..robots import KINDS, ROBOTS, make_robot
from ..sim.faults import RobotSpec
from ..sim.trajectory import GAIT_AMPLITUDE, THETA0_PAPER

CONTROLLERS = ("pd", "pd_rnn")
TRAJECTORIES = ("gait", "hold", "file")
# The parameter that `sweep.magnitude` sets, per fault type.
MAGNITUDE_PARAM = {"friction": "coulomb", "mass": "factor", "nonlinear": "magnitude",
                   "actuator": "effectiveness", "bias": "bias", "sensor": "noise_std"}


class ConfigError(ValueError):
    """A config value out of range or inconsistent; the message names the field and the fix."""


def _need(ok: bool, msg: str) -> None:
    if not ok:
        raise ConfigError(msg)


def _finite_pos(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


@dataclass
class RobotConfig:
    """The robot (the controller's nominal model) and its per-robot defaults (configs/robot/).

    The true plant is the same robot, with mass_scale and the faults on top."""

    # biped: the paper's Table 1 in closed form | mjcf: a rigid-body tree from robot.path (MJCF or
    # URDF), or the shipped file of robot.name | menagerie: the MuJoCo Menagerie model robot.name
    kind: str = "biped"
    # biped ('paper' is the same) | two_link | panda | iiwa14 | biped_mjcf (the biped through the
    # generic algorithm) | any label with robot.path | a Menagerie model (kind menagerie)
    name: str = "biped"
    path: str = ""  # kind=mjcf: an MJCF or URDF file (empty: the shipped robot robot.name)
    damping: bool = False  # an MJCF robot's nominal model includes the file's joint damping
    # The start posture (rad, one per joint; null: the file's 'home' keyframe) and the default
    # gait around it: amplitudes (rad per joint; null: 0.2 rad on each) and period (s).
    home: Optional[list[float]] = field(default_factory=lambda: list(THETA0_PAPER))
    gait_amplitude: Optional[list[float]] = field(default_factory=lambda: list(GAIT_AMPLITUDE))
    gait_period: float = 2.5
    omega_n: float = 20.0  # rad/s, the default closed-loop natural frequency of the PD (controller.omega_n)
    # The friction of the fault sets written for any robot (faults/arm_case2.yaml): Coulomb
    # (N m) and viscous (N m s/rad). Eq. 11 is explicit in the friction, so Ts viscous must stay
    # well below 2 lambda_min(M) (the lightest joint's inertia, kg m^2).
    friction_coulomb: float = 0.5
    friction_viscous: float = 2.0
    # Per-link factors on m_i and I_i of the *true* plant from t = 0: a model error the
    # controller does not know about. Empty or all 1: the exact nominal model.
    mass_scale: list[float] = field(default_factory=list)

    def __post_init__(self):
        _need(self.kind in KINDS, f"robot.kind must be one of {list(KINDS)}, got {self.kind!r}")
        _need(self.kind != "biped" or self.name in ("biped", "paper"),
              f"robot.kind=biped is the paper's biped (robot.name biped or paper), got robot.name={self.name!r}")
        _need(self.kind != "mjcf" or bool(self.path) or self.name in ROBOTS[2:],
              f"robot.name={self.name!r} is not a shipped robot ({list(ROBOTS[2:])}); robot=mjcf needs "
              "robot.path=<an MJCF or URDF file>")
        _need(self.kind != "menagerie" or bool(self.name),
              "robot=menagerie needs robot.name=<a Menagerie model, e.g. universal_robots_ur5e>")
        _need(all(_finite_pos(s) for s in self.mass_scale),
              f"robot.mass_scale must be positive factors, one per link, got {list(self.mass_scale)}")
        _need(_finite_pos(self.gait_period), f"robot.gait_period must be > 0 s, got {self.gait_period}")
        _need(_finite_pos(self.omega_n), f"robot.omega_n must be > 0 rad/s, got {self.omega_n}")
        _need(self.friction_coulomb >= 0 and self.friction_viscous >= 0,
              "robot.friction_coulomb and robot.friction_viscous must be >= 0")

    def spec(self) -> "RobotSpecInfo":
        """The robot's joints, links and home posture (loaded once per process)."""
        try:
            return _robot_info(self.kind, self.name, self.path, self.damping)
        except (ValueError, ImportError) as err:
            raise ConfigError(f"robot={self.name}: {err}") from None


@dataclass(frozen=True)
class RobotSpecInfo:
    """What config validation needs of a robot, without keeping the model."""

    faults: RobotSpec
    home: tuple[float, ...] | None

    @property
    def n(self) -> int:
        return self.faults.n


@functools.lru_cache(maxsize=16)
def _robot_info(kind: str, name: str, path: str, damping: bool) -> RobotSpecInfo:
    m = make_robot(name, path, kind=kind, damping=damping)
    home = m.home()
    return RobotSpecInfo(RobotSpec.of(m), None if home is None else tuple(home.tolist()))


@dataclass
class ControllerConfig:
    """Computed-torque PD (Eq. 13). Give kp and kd (dimensionless discrete gains), or leave them
    null to derive both from the closed-loop natural frequency omega_n (rad/s) and damping zeta."""

    kp: Optional[float] = None
    kd: Optional[float] = None
    # The controller's own nominal model: an MJCF or URDF file with the robot's joints (empty:
    # the robot's model). A model error of the user's choosing: the plant stays the robot's.
    model_path: str = ""
    # rad/s (configs/controller/pd.yaml takes the robot's robot.omega_n); the biped's 20 rad/s
    # with zeta = 1 and Ts = 5 ms gives KP = 0.00906, KD = 0.181.
    omega_n: float = 20.0
    zeta: float = 1.0

    def gains(self, dt: float) -> tuple[float, float]:
        if self.kp is not None and self.kd is not None:
            return float(self.kp), float(self.kd)
        return gains_from_frequency(self.omega_n, self.zeta, dt)

    def __post_init__(self):
        _need((self.kp is None) == (self.kd is None), "controller.kp and controller.kd: give both, or neither "
              "(then omega_n and zeta set them)")
        if self.kp is None:
            _need(_finite_pos(self.omega_n) and _finite_pos(self.zeta),
                  f"controller.omega_n (rad/s) and controller.zeta must be > 0, got {self.omega_n}, {self.zeta}")
        else:
            kp, kd = self.kp, self.kd
            _need(bool(in_jury_region(kp, kd)),
                  f"controller.kp={kp}, controller.kd={kd} lie outside the Jury stability region {JURY_REGION}")


@dataclass
class PlantConfig:
    """The true robot the controller drives (configs/plant/).

    torch: Eq. 11 on the robot's own model (with robot.mass_scale and the faults) | mujoco: the
    robot's MJCF file stepped by MuJoCo (rnnctl.MujocoPlant; robot=panda, biped_mjcf, mjcf, ...)."""

    kind: str = "torch"
    integrator: str = "implicitfast"  # mujoco: euler | implicitfast | implicit | rk4
    # mujoco: the setting under which MuJoCo's step is Eq. 11 (Euler, eulerdamp, constraints and
    # springs off, no torque clipping): the cross-check against plant=torch
    exact: bool = False
    joint_limits: bool = True  # mujoco: the file's joint limits act (as MuJoCo constraints)
    torque_limits: bool = True  # mujoco: commanded torques clipped to the file's limits
    threads: int = 1  # mujoco: MuJoCo threads stepping the batch (a result does not depend on it)

    def __post_init__(self):
        from ..control.mujoco_plant import INTEGRATORS

        _need(self.kind in ("torch", "mujoco"), f"plant.kind must be torch or mujoco, got {self.kind!r}")
        _need(self.integrator in INTEGRATORS, f"plant.integrator must be one of {list(INTEGRATORS)}, got "
              f"{self.integrator!r}")
        _need(isinstance(self.threads, int) and self.threads >= 1, f"plant.threads must be an integer >= 1, got "
              f"{self.threads!r}")
        if self.kind == "mujoco":
            from ..control.mujoco_plant import mujoco_problem

            problem = mujoco_problem()
            _need(problem is None, f"plant=mujoco: {problem}")


@dataclass
class RNNConfig:
    """The compensator (Eq. 6-8) and its training law (Eq. 21-23)."""

    hidden: int = 50  # hidden units (paper: 50)
    lam: float = 1.0  # sigmoid slope lambda
    beta: float = 0.8  # scaling factor of Eq. 22, in (0, 1] (paper: 0.8)
    law: str = "conic"  # conic (Eq. 23) | nlms (no bracketed correction) | fixed (constant lr)
    lr: float = 0.1  # the rate of law=fixed
    init: str = "zero_output"  # zero_output (V = 0, silent start) | paper (V, W ~ U(-1, 1))
    input: str = "theta"  # u(k): theta (measured angles) | error (e(k))
    truncate: bool = False  # drop the recurrent terms of J (ablation)
    train_w: bool = False  # also train W by a plain gradient with rate lr_w
    lr_w: float = 0.0
    guard_tol: float = 1e-3  # relative threshold of the Eq. 23 guard
    # The constant c of Eq. 23, alpha = c (1 + ||S||^2 / s) / den, in (0, 2]: 2 as printed; 1
    # is the reading the paper's proof supports (README). Also scales the nlms law.
    rate_scale: float = 2.0
    # Beyond the paper: cap Eq. 23's bracket 1 + ||S||^2 / s at this value (>= 1); null: unbounded.
    bracket_max: Optional[float] = None

    def __post_init__(self):
        _need(isinstance(self.hidden, int) and self.hidden >= 1, f"rnn.hidden must be an integer >= 1, got {self.hidden}")
        _need(_finite_pos(self.lam), f"rnn.lam (sigmoid slope) must be > 0, got {self.lam}")
        _need(0 < self.beta <= 1, f"rnn.beta must lie in (0, 1] (Theorem 2), got {self.beta}")
        _need(self.law in LAWS, f"rnn.law must be one of {list(LAWS)}, got {self.law!r}")
        _need(self.init in INITS, f"rnn.init must be one of {list(INITS)}, got {self.init!r}")
        _need(self.input in ("theta", "error"), f"rnn.input must be 'theta' or 'error', got {self.input!r}")
        _need(_finite_pos(self.lr), f"rnn.lr must be > 0, got {self.lr}")
        _need(not self.train_w or _finite_pos(self.lr_w), "rnn.train_w=true needs rnn.lr_w > 0")
        _need(self.guard_tol >= 0, f"rnn.guard_tol must be >= 0, got {self.guard_tol}")
        _need(_finite_pos(self.rate_scale) and self.rate_scale <= 2,
              f"rnn.rate_scale (the constant c of Eq. 23) must lie in (0, 2]; 2 is the printed value, got {self.rate_scale}")
        _need(self.bracket_max is None or (math.isfinite(self.bracket_max) and self.bracket_max >= 1),
              f"rnn.bracket_max must be a number >= 1, or null for the paper's unbounded bracket, got {self.bracket_max}")


@dataclass
class TrajectoryConfig:
    """Reference theta_d(t). kind: gait (rnnctl's default, see rnnctl.sim.trajectory) | hold | file.

    theta0 and amplitude default to the robot's (configs/trajectory/*.yaml interpolate
    robot.home and robot.gait_amplitude); null takes the robot file's home posture and 0.2 rad."""

    kind: str = "gait"
    theta0: Optional[list[float]] = field(default_factory=lambda: list(THETA0_PAPER))  # rad, the start posture
    amplitude: Optional[list[float]] = field(default_factory=lambda: list(GAIT_AMPLITUDE))  # rad, gait only
    period: float = 2.5  # s, gait only
    path: str = ""  # kind=file: CSV or NPZ, time (s) + one angle (rad) per joint

    def __post_init__(self):
        _need(self.kind in TRAJECTORIES, f"trajectory.kind must be one of {list(TRAJECTORIES)}, got {self.kind!r}")
        _need(self.theta0 is None or (len(self.theta0) >= 1 and all(math.isfinite(x) for x in self.theta0)),
              f"trajectory.theta0 must be finite angles (rad), one per joint, got {self.theta0}")
        _need(self.amplitude is None or all(math.isfinite(x) for x in self.amplitude),
              f"trajectory.amplitude must be finite angles (rad), one per joint, got {self.amplitude}")
        _need(_finite_pos(self.period), f"trajectory.period must be > 0 s, got {self.period}")
        _need(self.kind != "file" or bool(self.path), "trajectory=file needs trajectory.path=<CSV or NPZ file>")

    def start(self, robot: RobotSpecInfo) -> list[float]:
        """theta0, or the robot's home posture where it is null."""
        if self.theta0 is not None:
            return list(self.theta0)
        if robot.home is None:
            raise ConfigError("trajectory.theta0 is null and the robot has no home posture; give trajectory.theta0")
        return list(robot.home)

    def amplitudes(self, robot: RobotSpecInfo) -> list[float]:
        return list(self.amplitude) if self.amplitude is not None else [0.2] * robot.n


@dataclass
class FaultsConfig:
    """Disturbances and faults: a list of {type: ..., parameters}; types are those of
    rnnctl.sim.faults (friction, mass, nonlinear, actuator, bias, sensor)."""

    name: str = "paper_case2"
    items: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self):
        for i, spec in enumerate(self.items):
            kind = dict(spec).get("type")
            _need(kind in FAULT_TYPES, f"faults.items[{i}].type must be one of {sorted(FAULT_TYPES)}, got {kind!r}")

    def check(self, robot: RobotSpec) -> None:
        """ConfigError unless every item builds for this robot (its joints and links)."""
        for i, spec in enumerate(self.items):
            spec = dict(spec)
            kind = spec.pop("type")
            try:
                make_fault(kind, **spec).bind(1, {"dtype": torch.float64, "device": "cpu"}, robot)
            except (ValueError, TypeError) as err:
                raise ConfigError(f"faults.items[{i}] ({kind}) on {robot.name}: {err}; choose a fault set for this "
                                  f"robot (faults=..., e.g. faults=none) or override the item") from None


@dataclass
class SweepConfig:
    """Vectorized sweep axes: their product becomes the batch of one job (one rollout each)."""

    beta: list[float] = field(default_factory=list)  # empty: [rnn.beta]
    seeds: int = 1  # rollouts per combination, seeds seed, seed + 1, ...
    fault: int = -1  # which entry of faults.items the onset and magnitude lists act on
    onset: list[float] = field(default_factory=list)  # s; empty: as configured
    magnitude: list[float] = field(default_factory=list)  # the fault's MAGNITUDE_PARAM; empty: as configured

    def __post_init__(self):
        _need(all(0 < b <= 1 for b in self.beta), f"sweep.beta values must lie in (0, 1], got {list(self.beta)}")
        _need(isinstance(self.seeds, int) and self.seeds >= 1, f"sweep.seeds must be an integer >= 1, got {self.seeds}")
        _need(all(math.isfinite(o) and o >= 0 for o in self.onset), f"sweep.onset values must be >= 0 s, got {list(self.onset)}")


@dataclass
class SimConfig:
    """The run: horizon, numerics, recording, divergence bounds."""

    steps: int = 1000  # paper: 1000 steps = 5 s
    dt: float = 0.005  # s, the sampling period Ts (paper: 5 ms)
    device: str = "cpu"
    dtype: str = "float64"  # float64 | float32
    # torch intra-op threads for this job: auto (one below 256 rollouts, else the free cores
    # shared among concurrent jobs; rnnctl/sim/threads.py has the measurements), 0 (all cores) or n.
    threads: str = "auto"
    # torch.compile the closed-loop step: auto (only where it pays: long runs of small
    # batches; rnnctl/sim/compiled.py has the measurements), true or false; scan
    # (experimental): blocks of 100 steps as one compiled scan each (rnnctl/sim/scan.py).
    compile: str = "auto"
    # the scan's most rollouts per call of its compiled program: a larger batch runs in as few
    # equal chunks as that allows (a smaller one in one a free core, of 8 or more rollouts), one
    # thread per free core taking them (null: the measured default, rnnctl/sim/scan.py; 0: the
    # whole batch at once)
    scan_chunk: Optional[int] = None
    # the scan's steps per iteration, a divisor of its block of 100 (null: 1). 2: faster for the
    # biped (from 32 rollouts, and at B = 1 with the buffer pool), a longer compile (docs/speed.md)
    scan_unroll: Optional[int] = None
    # with the scan, take its compiled program from an AOTInductor package kept on disk, built the
    # first time a configuration runs (rnnctl/sim/package.py: a warm start of a few seconds, without
    # torch.compile's trace); false: torch.compile's program
    scan_package: bool = False
    # with the scan, run its blocks as the recorded C++ kernels of one compiled iteration, from a
    # C++ loop with fixed buffers (rnnctl/sim/replay.py: faster at small batches): auto (where the
    # step has no matrix products: the biped, not the rigid-body robots), true or false
    scan_replay: str = "auto"
    record: list[str] = field(default_factory=lambda: list(DEFAULT_RECORD))
    record_every: int = 1  # keep every k-th step of the recorded signals
    # dtype of the recorded signals (rollout.npz, checkpoints): float32 (half the size; 7 digits,
    # for figures and inspection: every metric is computed in the run's dtype), float64 or same
    record_dtype: str = "float32"
    angle_bound: float = 100.0  # rad; |theta| past it = diverged
    velocity_bound: float = 1000.0  # rad/s; |thd| past it = diverged
    recovery_tol: float = 0.01  # rad, max_j |e_j| threshold of the recovery time
    # rad: a rollout whose max_j |e_j| over the run exceeds it has failed ("tracking"); 0.3 rad
    # (17 degrees) is 2.5 times the worst PD error of the paper cases (README).
    failure_tol: float = 0.3
    progress: Optional[bool] = None  # progress bar; null: when attached to a terminal
    checkpoint_every: int = 0  # steps between checkpoints/step_<k>.pt in the run dir; 0: none

    def __post_init__(self):
        _need(isinstance(self.steps, int) and self.steps >= 1, f"sim.steps must be an integer >= 1, got {self.steps}")
        _need(_finite_pos(self.dt), f"sim.dt (the sampling period Ts) must be > 0 s, got {self.dt}")
        _need(self.dtype in ("float64", "float32"), f"sim.dtype must be float64 or float32, got {self.dtype!r}")
        try:
            dev = torch.device(self.device)
        except RuntimeError:
            raise ConfigError(f"sim.device: {self.device!r} is not a torch device; use cpu, cuda or cuda:N") from None
        if dev.type == "cuda":
            _need(torch.cuda.is_available(), f"sim.device={self.device}: CUDA is not available here; use sim.device=cpu")
        elif dev.type == "mps":
            _need(torch.backends.mps.is_available(), f"sim.device={self.device}: MPS is not available; use sim.device=cpu")
        else:
            _need(dev.type == "cpu", f"sim.device must be cpu, cuda or mps, got {self.device!r}")
        _need(str(self.threads) == "auto" or (str(self.threads).isdigit()),
              f"sim.threads must be auto or an integer >= 0 (0: all cores), got {self.threads!r}")
        if isinstance(self.compile, bool):
            self.compile = "true" if self.compile else "false"
        _need(str(self.compile).lower() in ("auto", "true", "false", "scan"),
              f"sim.compile must be auto, true, false or scan, got {self.compile!r}")
        self.compile = str(self.compile).lower()
        _need(self.scan_chunk is None or (isinstance(self.scan_chunk, int) and not isinstance(self.scan_chunk, bool)
                                          and self.scan_chunk >= 0),
              f"sim.scan_chunk must be null (the default) or an integer >= 0 (0: the whole batch), got {self.scan_chunk!r}")
        try:
            check_unroll(self.scan_unroll)  # the scan's own check (its block, its default)
        except ValueError:
            raise ConfigError(f"sim.scan_unroll must be null (the default, {SCAN_UNROLL}) or a positive integer that "
                              f"divides the scan's block of {SCAN_BLOCK} steps (1, 2, 4, 5, ...), "
                              f"got {self.scan_unroll!r}") from None
        _need(isinstance(self.scan_package, bool), f"sim.scan_package must be true or false, got {self.scan_package!r}")
        _need(str(self.scan_replay).lower() in ("auto", "true", "false"),
              f"sim.scan_replay must be auto, true or false, got {self.scan_replay!r}")
        unknown = sorted(set(self.record) - set(SIGNALS))
        _need(not unknown, f"sim.record has unknown signal(s) {unknown}; choose from {list(SIGNALS)}")
        _need(isinstance(self.record_every, int) and self.record_every >= 1, "sim.record_every must be an integer >= 1")
        _need(self.record_dtype in ("float32", "float64", "same"),
              f"sim.record_dtype must be float32, float64 or same (the run's dtype), got {self.record_dtype!r}")
        _need(_finite_pos(self.angle_bound) and _finite_pos(self.velocity_bound), "sim.angle_bound and sim.velocity_bound must be > 0")
        _need(_finite_pos(self.recovery_tol), f"sim.recovery_tol must be > 0 rad, got {self.recovery_tol}")
        _need(_finite_pos(self.failure_tol), f"sim.failure_tol must be > 0 rad, got {self.failure_tol}")
        _need(isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 0,
              f"sim.checkpoint_every must be an integer >= 0 (0: no checkpoints), got {self.checkpoint_every}")

    def replay_setting(self) -> bool | str:
        """sim.scan_replay as rnnctl.simulate takes it: True, False or "auto" (YAML and the
        command line give true and false as strings here)."""
        return {"true": True, "false": False}.get(str(self.scan_replay).lower(), "auto")


@dataclass
class ExperimentConfig:
    """What the run compares and what it writes."""

    name: str = "paper_case2"
    controllers: list[str] = field(default_factory=lambda: ["pd", "pd_rnn"])
    plots: bool = True  # figures (Figs. 6-11 and the posture filmstrip)

    def __post_init__(self):
        bad = sorted(set(self.controllers) - set(CONTROLLERS))
        _need(self.controllers and not bad, f"experiment.controllers must be a non-empty list from {list(CONTROLLERS)}, "
              f"got {list(self.controllers)}")


@dataclass
class AppConfig:
    robot: RobotConfig = field(default_factory=RobotConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    rnn: RNNConfig = field(default_factory=RNNConfig)
    trajectory: TrajectoryConfig = field(default_factory=TrajectoryConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    sweep: SweepConfig = field(default_factory=SweepConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    seed: int = 0  # base seed: RNN weights and measurement noise of rollout i use seed + (i's seed index)
    # a run directory (its last checkpoint) or a checkpoints/step_<k>.pt to continue from, to
    # sim.steps (longer: extend a finished run); the run's config comes from the checkpoint
    resume: Optional[str] = None
    overwrite: bool = False  # allow writing into a run dir that already holds results

    def __post_init__(self):
        robot = self.robot.spec()
        n, L = robot.n, len(robot.faults.link_names)
        _need(not self.robot.mass_scale or len(self.robot.mass_scale) == L,
              f"robot.mass_scale must have one factor per link of {robot.faults.name} ({L}: "
              f"{list(robot.faults.link_names)}), got {len(self.robot.mass_scale)}")
        if self.trajectory.kind != "file":
            th0 = self.trajectory.start(robot)
            _need(len(th0) == n, f"trajectory.theta0 has {len(th0)} angles; {robot.faults.name} has {n} joints "
                  f"{list(robot.faults.joint_names)} (set robot.home or trajectory.theta0)")
            amp = self.trajectory.amplitudes(robot)
            _need(self.trajectory.kind != "gait" or len(amp) == n,
                  f"trajectory.amplitude has {len(amp)} angles; {robot.faults.name} has {n} joints (set "
                  "robot.gait_amplitude or trajectory.amplitude)")
        self.faults.check(robot.faults)
        if self.plant.kind == "mujoco":
            _need(self.robot.kind in ("mjcf", "menagerie"),
                  "plant=mujoco steps the robot's MJCF file; robot=biped is the closed form and has none: use "
                  "robot=biped_mjcf (the same biped as an MJCF tree), robot=panda or robot=mjcf robot.path=<file>")
            _need(not any(x != 1.0 for x in self.robot.mass_scale),
                  "robot.mass_scale scales the torch plant's links; with plant=mujoco edit the masses in the robot's "
                  "file, or add a mass fault with onset 0")
            _need(self.sim.compile not in ("true", "scan"), f"sim.compile={self.sim.compile}: the MuJoCo plant steps "
                  "outside torch, so the step runs eagerly; use sim.compile=auto or false with plant=mujoco")
        if self.controller.model_path:
            try:
                nominal = _robot_info("mjcf", "nominal", self.controller.model_path, self.robot.damping).faults
            except (ValueError, ImportError) as err:
                raise ConfigError(f"controller.model_path: {err}") from None
            _need(nominal.joint_names == robot.faults.joint_names and nominal.link_names == robot.faults.link_names,
                  f"controller.model_path={self.controller.model_path} has joints {list(nominal.joint_names)} and "
                  f"links {list(nominal.link_names)}; the robot {robot.faults.name} has {list(robot.faults.joint_names)} "
                  f"and {list(robot.faults.link_names)}: the nominal model must describe the same robot")
        if self.controller.kp is None:  # explicit gains were checked by ControllerConfig
            c = self.controller
            try:
                gains_from_frequency(c.omega_n, c.zeta, self.sim.dt)  # raises outside the Jury region
            except ValueError as err:
                raise ConfigError(f"controller.omega_n={c.omega_n}, controller.zeta={c.zeta} at sim.dt={self.sim.dt}: "
                                  f"{err}") from None
        _need(self.resume is None or bool(self.resume), "resume must be a run directory or a checkpoint file")
        n = len(self.faults.items)
        if self.sweep.onset or self.sweep.magnitude:
            _need(n > 0 and -n <= self.sweep.fault < n,
                  f"sweep.fault={self.sweep.fault} must index faults.items (it has {n} entries)")


def sampling_warning(cfg: "AppConfig") -> str | None:
    """A one-line warning where Ts is far too coarse for the closed loop, else None.

    The closed-loop poles z of Eq. 16 map to s = ln(z) / Ts; |ln z| = omega Ts is the loop's
    bandwidth per sample (omega_n Ts for the critically damped default). Sampling at least
    about 12 times faster than the loop (omega Ts <= 0.5) is the usual rule for a discrete
    controller to behave like its continuous design; well past it the model's Euler step
    (Eq. 10-11) and the gains stop describing the robot.
    """
    import cmath

    dt = cfg.sim.dt
    kp, kd = cfg.controller.gains(dt)
    b, c = kp + kd - 2, 1 - kd
    disc = cmath.sqrt(b * b - 4 * c)
    poles = [(-b + sgn * disc) / 2 for sgn in (1, -1)]
    wts = max(abs(cmath.log(z)) if abs(z) > 1e-300 else math.inf for z in poles)
    if wts <= 0.5:
        return None
    if not math.isfinite(wts):
        return (f"Ts = sim.dt = {dt:g} s is far too coarse for this controller: its poles sit at z = 0 (omega Ts "
                "beyond 690); keep omega Ts below about 0.5 with a lower controller.omega_n or a smaller sim.dt")
    return (f"Ts = sim.dt = {dt:g} s is far too coarse for this controller: omega Ts = {wts:.2f} (closed-loop "
            f"bandwidth {wts / dt:.3g} rad/s); keep omega Ts below about 0.5, i.e. sim.dt <= {0.5 * dt / wts:.2g} s "
            "or a lower controller.omega_n")


def register_configs() -> None:
    """Store the schema as 'base_config' (configs/config.yaml lists it first in its defaults)."""
    ConfigStore.instance().store(name="base_config", node=AppConfig)


def _unknown_keys(node, schema, prefix="") -> list[str]:
    """Keys of a composed config that the dataclass schema does not define (e.g. added with +)."""
    import dataclasses

    fields = {f.name: f for f in dataclasses.fields(schema)}
    out = []
    for key in node.keys():
        if key == "hydra":
            continue
        if key not in fields:
            out.append(f"{prefix}{key}")
            continue
        sub = fields[key].default_factory if fields[key].default_factory is not dataclasses.MISSING else None
        if isinstance(node[key], DictConfig) and sub is not None and dataclasses.is_dataclass(sub):
            out += _unknown_keys(node[key], sub, f"{prefix}{key}.")
    return out


def config_keys(cfg: DictConfig, prefix: str = "") -> list[str]:
    """Every key of a config as a dotted path ("rnn.beta", "sim.steps", ...), lists as leaves."""
    out = []
    for key in cfg.keys():
        if key == "hydra":
            continue
        path = f"{prefix}{key}"
        out.append(path)
        node = cfg[key]
        if isinstance(node, DictConfig):
            out += config_keys(node, path + ".")
    return out


def to_app_config(cfg: DictConfig) -> AppConfig:
    """Build (and so validate) the dataclasses; raises ConfigError with a field-naming message."""
    import difflib

    unknown = _unknown_keys(cfg, AppConfig)
    if unknown:
        known = [k for k in config_keys(cfg) if k not in unknown]
        hints = []
        for u in unknown:
            best = difflib.get_close_matches(u, known, n=1, cutoff=0.6)
            hints.append(f"{u} (did you mean {best[0]}?)" if best else u)
        raise ConfigError(f"unknown config key {', '.join(hints)}; python train_sim.py --help lists the keys")
    try:
        obj = OmegaConf.to_object(cfg)
    except ConfigError:
        raise
    except Exception as err:  # OmegaConf validation errors: wrong types, missing values
        raise ConfigError(str(err).split("\n")[0]) from None
    if not isinstance(obj, AppConfig):
        raise ConfigError("the config does not follow the rnnctl schema (base_config missing from the defaults list)")
    return obj


def default_config_dir():
    """configs/, through the package rnnctl.configs (a checkout, an editable or a wheel install)."""
    from importlib import resources
    from pathlib import Path

    return Path(str(resources.files("rnnctl.configs")))


def compose(*overrides: str, config_dir: str | None = None) -> AppConfig:
    """The validated AppConfig of ``train_sim.py`` with these command-line overrides, for use
    from Python (a notebook, a script): ``compose("experiment=beta_sweep", "sim.steps=200")``.

    config_dir: the configs/ folder (default: the package's own, rnnctl.configs, as installed).
    """
    from pathlib import Path

    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    d = Path(config_dir) if config_dir else default_config_dir()
    if not (d / "config.yaml").is_file():
        raise ConfigError(f"no configs/config.yaml at {d}; pass config_dir= the project's configs folder")
    register_configs()
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(d), version_base="1.3"):
            return to_app_config(hydra_compose("config", overrides=list(overrides)))
    finally:
        GlobalHydra.instance().clear()
