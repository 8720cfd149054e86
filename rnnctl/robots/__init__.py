"""Robots: what the controller and the plant ask of a robot, and the robots rnnctl knows.

    base        RobotModel: the protocol (n joints, M(q), C(q, qd) qd + G(q), link scales)
    biped       BipedModel: the paper's 7-link biped in closed form (Eq. 1, Table 1)
    rigid_body  RigidBodyModel: RNEA + CRBA for any fixed-base tree of hinge and slide joints
    mjcf        load_mjcf: a RigidBodyModel from an MJCF or URDF file (through MuJoCo's compiler)
    data/       the shipped robots' MJCF files, each with its source and licence

:func:`make_robot` is the one place a robot is made from a name: ``biped`` (the default; also
``paper``), the shipped MJCF robots ``two_link``, ``panda``, ``iiwa14`` and ``biped_mjcf``,
any MJCF or URDF file (kind "mjcf"), and a MuJoCo Menagerie model by name (kind "menagerie").
"""
from __future__ import annotations

import torch

from .base import RobotModel
from .biped import BipedModel
from .mjcf import SHIPPED, data_path, load_mjcf
from .rigid_body import RigidBodyModel

ROBOTS = ("biped", "paper", "two_link", "panda", "iiwa14", "biped_mjcf")  # the names make_robot knows
KINDS = ("biped", "mjcf", "menagerie")


def make_robot(name: str = "biped", path: str = "", *, kind: str | None = None, dtype: torch.dtype = torch.float64,
               device: torch.device | str | None = None, damping: bool = False) -> RobotModel:
    """The robot called ``name``: the biped in closed form ("biped", also "paper"), a shipped MJCF
    robot (ROBOTS), or, by kind:

    * ``kind="mjcf"`` with ``path``: any MJCF or URDF file (``name`` labels it);
    * ``kind="menagerie"``: the MuJoCo Menagerie model ``name`` (e.g. "universal_robots_ur5e"),
      through the mujoco-menagerie package, which downloads it on first use (network needed).

    damping: keep the file's joint damping in the model's bias (RigidBodyModel)."""
    kind = kind or ("biped" if name in ("biped", "paper") else "mjcf")
    if kind not in KINDS:
        raise ValueError(f"unknown robot kind {kind!r}; choose one of {list(KINDS)}")
    if kind == "biped":
        return BipedModel.paper(dtype=dtype, device=device)
    label = name if kind == "menagerie" or not path or name != "mjcf" else None
    return load_mjcf(robot_source(name, path, kind=kind), dtype=dtype, device=device, damping=damping, name=label)


def robot_source(name: str = "biped", path: str = "", *, kind: str | None = None):
    """What MuJoCo compiles for the robot ``name`` (a file path, or a Menagerie MjModel): the
    file behind make_robot's model, which the MuJoCo plant steps. ValueError for the biped in
    closed form, which has no file (its MJCF twin is ``biped_mjcf``)."""
    kind = kind or ("biped" if name in ("biped", "paper") else "mjcf")
    if kind == "biped":
        raise ValueError("the biped in closed form has no MJCF file; its MJCF twin is robot biped_mjcf")
    if kind == "menagerie":
        return menagerie_model(name)
    if path:
        return path
    if name in ROBOTS[2:]:
        return str(data_path(name.replace("_mjcf", "")))
    raise ValueError(f"unknown robot {name!r}: choose one of {list(ROBOTS)}, or give an MJCF or URDF file "
                     "(robot=mjcf robot.path=...)")


def menagerie_model(name: str):
    """The compiled MjModel of a MuJoCo Menagerie robot (its directory name), its default model
    file, through the mujoco-menagerie package (which downloads it on first use)."""
    if not name:
        raise ValueError("robot=menagerie needs robot.name=<a Menagerie model, e.g. universal_robots_ur5e>")
    try:
        import mujoco_menagerie as mm  # type: ignore[import-not-found]
    except ImportError:
        raise ImportError("robot=menagerie needs the mujoco-menagerie package (pip install mujoco-menagerie) and the "
                          "network on first use; offline, use robot=mjcf robot.path=<the model's XML file>") from None
    try:
        robot = mm.get(name)
        return robot.model(robot.default_model)
    except Exception as err:  # unknown name, no network, ...: the package's own words
        raise ValueError(f"MuJoCo Menagerie could not give {name!r}: {type(err).__name__}: "
                         f"{str(err).strip().splitlines()[0] if str(err).strip() else ''}") from None


__all__ = ["BipedModel", "KINDS", "RigidBodyModel", "RobotModel", "ROBOTS", "SHIPPED", "load_mjcf", "make_robot", "robot_source"]
