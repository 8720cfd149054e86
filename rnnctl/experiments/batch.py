"""From a config to the objects of one batch: rollout specs, robot, controller, faults, network.

    from rnnctl import build, compose
    batch = build(compose("experiment=beta_sweep", "sim.steps=200"))
    res = batch.simulate()                       # an rnnctl.sim.rollout.RolloutResult
    batch.specs[3].label, res.metrics[3]["mse"]

The sweep axes of a config (``sweep.beta``, ``sweep.onset``, ``sweep.magnitude``,
``sweep.seeds``) expand into the batch dimension: one rollout per combination, described by
a :class:`RolloutSpec`. Nothing here writes files (that is rnnctl.experiments.app).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..control.compensator import RNNCompensator
from ..control.controller import ComputedTorquePD
from ..control.mujoco_plant import MujocoPlant
from ..robots import RobotModel, load_mjcf, make_robot, robot_source
from .config import MAGNITUDE_PARAM, AppConfig, ConfigError
from ..sim.faults import FAULT_TYPES, FaultSet, make_fault
from ..sim.metrics import fault_key, group_key
from ..sim.rollout import RolloutResult, simulate
from ..sim.trajectory import FileTrajectory, GaitTrajectory, HoldTrajectory, Trajectory


@dataclass
class RolloutSpec:
    """One rollout of the batch.

    controller: "pd" or "pd_rnn"; beta, law, rate_scale: the training law (None for PD);
    seed: the weight and noise seed; faults: the fault specs with this rollout's values.
    """

    label: str
    controller: str
    beta: float | None
    seed: int
    faults: list[dict]
    law: str | None = None
    rate_scale: float | None = None

    @property
    def fault_key(self) -> str:
        """The fault setting as a canonical string: rollouts with equal keys face the same faults."""
        return fault_key(self.faults)

    @property
    def group_key(self) -> tuple:
        """(controller, beta, law, rate_scale, fault setting): rollouts that differ only by seed."""
        return group_key(self)


def _seed_dependent_pd(items: list[dict], cfg: AppConfig) -> bool:
    """Can a PD rollout's result depend on its seed? Only through measurement noise."""
    noisy = any(f["type"] == "sensor" and f.get("noise_std", 0.0) > 0 for f in items)
    sw = cfg.sweep
    swept = bool(sw.magnitude) and items and items[sw.fault % len(items)]["type"] == "sensor"
    return noisy or bool(swept)


def expand_sweep(cfg: AppConfig) -> list[RolloutSpec]:
    """The product of controllers x beta x onset x magnitude x seeds. PD rollouts carry no beta,
    and run once per fault setting unless measurement noise makes them depend on the seed."""
    items = [dict(s) for s in cfg.faults.items]
    sw = cfg.sweep
    betas = list(sw.beta) or [cfg.rnn.beta]
    onsets = list(sw.onset) or [None]
    mags = list(sw.magnitude) or [None]
    seeds = [cfg.seed + i for i in range(sw.seeds)]
    pd_seeds = seeds if _seed_dependent_pd(items, cfg) else seeds[:1]
    target = sw.fault % len(items) if items else None
    specs = []
    for ctrl in cfg.experiment.controllers:
        rnn = ctrl == "pd_rnn"
        for beta, onset, mag, seed in itertools.product(betas if rnn else [None], onsets, mags,
                                                        seeds if rnn else pd_seeds):
            faults = [dict(s) for s in items]
            tags = [ctrl if not rnn or len(betas) == 1 else f"{ctrl} beta={beta:g}"]
            if onset is not None:
                faults[target]["onset"] = float(onset)
                tags.append(f"onset={onset:g}")
            if mag is not None:
                faults[target][MAGNITUDE_PARAM[faults[target]["type"]]] = float(mag)
                tags.append(f"{MAGNITUDE_PARAM[faults[target]['type']]}={mag:g}")
            if len(seeds if rnn else pd_seeds) > 1:
                tags.append(f"seed={seed}")
            specs.append(RolloutSpec(" ".join(tags), ctrl, beta, seed, faults,
                                     cfg.rnn.law if rnn else None, cfg.rnn.rate_scale if rnn else None))
    return specs


def build_faults(specs: list[RolloutSpec], dtype, device, robot: RobotModel | None = None) -> FaultSet:
    """One FaultSet for the batch of this robot (None: the biped); parameters that differ
    between rollouts become (B,) tensors."""
    B = len(specs)
    if not specs[0].faults:
        return FaultSet([], B, dtype, device, robot=robot)
    faults = []
    for i, first in enumerate(specs[0].faults):
        params = {}
        for key, v in first.items():
            if key == "type":
                continue
            vals = [s.faults[i][key] for s in specs]
            if isinstance(v, (int, float)) and not isinstance(v, bool) and any(x != v for x in vals):
                params[key] = torch.tensor(vals, dtype=dtype)
            else:
                params[key] = v
        faults.append(make_fault(first["type"], **params))
    return FaultSet(faults, B, dtype, device, robot=robot)


def build_trajectory(cfg: AppConfig) -> Trajectory:
    t, robot = cfg.trajectory, cfg.robot.spec()
    if t.kind == "gait":
        return GaitTrajectory(tuple(t.start(robot)), tuple(t.amplitudes(robot)), t.period)
    if t.kind == "hold":
        return HoldTrajectory(tuple(t.start(robot)))
    return FileTrajectory(t.path, joints=robot.n)


def check_joint_range(ref: Tensor, robot: RobotModel) -> None:
    """ConfigError where the reference (T, n) leaves a joint's range (the robot file's limits)."""
    rng = robot.joint_range()
    if rng is None:
        return
    lo, hi = ref.min(0).values.cpu(), ref.max(0).values.cpu()
    rng = rng.cpu().to(lo.dtype)
    for j in range(robot.n):
        if lo[j] < rng[j, 0] - 1e-9 or hi[j] > rng[j, 1] + 1e-9:
            raise ConfigError(f"the reference trajectory takes joint {robot.joint_names[j]} to [{lo[j]:.3f}, {hi[j]:.3f}] "
                              f"rad, outside its range [{rng[j, 0]:.3f}, {rng[j, 1]:.3f}] in {robot.name}'s file; "
                              "lower trajectory.amplitude or move trajectory.theta0")


def fault_onsets(items: list[dict]) -> list[float]:
    """The onset (s) of each fault spec, the class default where the spec gives none."""
    return [float(f.get("onset", FAULT_TYPES[f["type"]].__dataclass_fields__["onset"].default)) for f in items]


@dataclass
class Batch:
    """Everything one job simulates, built from a config by :func:`build`.

    specs: one RolloutSpec per rollout (B); model: the nominal robot; plant_model: the true
    robot before faults for the torch plant (None: the nominal one); plant: the MuJoCo plant
    (plant=mujoco; None: Eq. 11); controller, faults, compensator (None when
    no rollout uses the RNN); reference: (steps + 2, n) theta_d (rad); use_rnn: (B,) bool;
    acting: (B, F) bool, which fault acts in which rollout within the run; late: the
    "type@onset" of the faults that act in no rollout (their onset is past the run's end).
    """

    cfg: AppConfig
    specs: list[RolloutSpec]
    model: RobotModel
    plant_model: RobotModel | None
    controller: ComputedTorquePD
    faults: FaultSet
    compensator: RNNCompensator | None
    reference: Tensor
    use_rnn: Tensor
    acting: Tensor
    late: list[str] = field(default_factory=list)
    plant: MujocoPlant | None = None

    @property
    def size(self) -> int:
        return len(self.specs)

    def faults_acted(self, b: int) -> list[str]:
        """The types of the faults that act in rollout b."""
        return [s["type"] for s, on in zip(self.specs[b].faults, self.acting[b].tolist()) if on]

    def simulate(self, **kw) -> RolloutResult:
        """rnnctl.simulate with the config's settings; keyword arguments override them
        (progress, checkpoint_every, on_checkpoint, start_state, record, ...)."""
        c = self.cfg
        args = dict(plant_model=self.plant_model, plant=self.plant, seeds=[s.seed for s in self.specs], rnn_input=c.rnn.input,
                    record=c.sim.record, record_every=c.sim.record_every,
                    record_dtype=None if c.sim.record_dtype == "same" else getattr(torch, c.sim.record_dtype),
                    angle_bound=c.sim.angle_bound,
                    velocity_bound=c.sim.velocity_bound, recovery_tol=c.sim.recovery_tol, progress=c.sim.progress,
                    checkpoint_every=c.sim.checkpoint_every, compile=c.sim.compile, threads=c.sim.threads,
                    scan_chunk=c.sim.scan_chunk, scan_unroll=c.sim.scan_unroll, scan_package=c.sim.scan_package,
                    scan_replay=c.sim.replay_setting())
        args.update(kw)
        return simulate(self.model, self.controller, self.reference, c.sim.steps, self.size, self.faults,
                        self.compensator, use_rnn=self.use_rnn, **args)


def build(cfg: AppConfig) -> Batch:
    """The batch of a config; ConfigError (one line, naming the fix) for inputs that show their
    problem only once built (a trajectory file, a fault parameter)."""
    dtype = {"float64": torch.float64, "float32": torch.float32}[cfg.sim.dtype]
    device = torch.device(cfg.sim.device)
    dt, steps = cfg.sim.dt, cfg.sim.steps
    specs = expand_sweep(cfg)
    B = len(specs)
    try:
        robot = make_robot(cfg.robot.name, cfg.robot.path, kind=cfg.robot.kind, dtype=dtype, device=device,
                           damping=cfg.robot.damping)
        nominal = robot if not cfg.controller.model_path else load_mjcf(
            cfg.controller.model_path, dtype=dtype, device=device, damping=cfg.robot.damping, name=robot.name)
        ref = build_trajectory(cfg).table(steps, dt, dtype=dtype, device=device)
        faults = build_faults(specs, dtype, device, nominal)
    except (ValueError, ImportError) as err:
        raise ConfigError(str(err)) from None
    check_joint_range(ref, nominal)
    acting = faults.acting_by((steps - 1) * dt)
    late = [f"{s['type']}@{o:g}s" for f_i, (s, o) in enumerate(zip(specs[0].faults, fault_onsets(specs[0].faults)))
            if not bool(acting[:, f_i].any())] if specs[0].faults else []
    # The true robot: the robot's own model (the nominal one unless controller.model_path or
    # robot.mass_scale says otherwise), or its file in MuJoCo.
    plant_model = robot if robot is not nominal else None
    if any(x != 1.0 for x in cfg.robot.mass_scale):
        plant_model = robot.with_mass_scale(torch.tensor(cfg.robot.mass_scale, dtype=dtype, device=device))
    plant = None
    if cfg.plant.kind == "mujoco":
        p = cfg.plant
        try:
            plant = MujocoPlant(robot_source(cfg.robot.name, cfg.robot.path, kind=cfg.robot.kind), B, dt,
                                integrator=p.integrator, exact=p.exact, joint_limits=p.joint_limits,
                                torque_limits=p.torque_limits, threads=p.threads, dtype=dtype, device=device,
                                name=robot.name)
        except (ValueError, ImportError) as err:
            raise ConfigError(f"plant=mujoco: {err}") from None
        plant_model = None
    kp, kd = cfg.controller.gains(dt)
    controller = ComputedTorquePD(nominal, dt, kp, kd)
    use_rnn = torch.tensor([s.controller == "pd_rnn" for s in specs], device=device)
    r = cfg.rnn
    compensator = None
    if bool(use_rnn.any()):
        betas = torch.tensor([s.beta if s.beta is not None else r.beta for s in specs], dtype=dtype)
        compensator = RNNCompensator(
            nominal.n, nominal.n, r.hidden, batch=B, lam=r.lam, beta=betas, law=r.law, init=r.init, dtype=dtype,
            device=device, generator=[torch.Generator().manual_seed(s.seed) for s in specs], lr=r.lr,
            truncate=r.truncate, train_w=r.train_w, lr_w=r.lr_w, guard_tol=r.guard_tol, rate_scale=r.rate_scale,
            bracket_max=r.bracket_max)
    return Batch(cfg, specs, nominal, plant_model, controller, faults, compensator, ref, use_rnn, acting, late, plant)
