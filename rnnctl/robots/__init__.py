"""Robots: what the controller and the plant ask of a robot, and the robots rnnctl knows.

    base        RobotModel: the protocol (n joints, M(q), C(q, qd) qd + G(q), link scales)
    biped       BipedModel: the paper's 7-link biped in closed form (Eq. 1, Table 1)
    rigid_body  RigidBodyModel: RNEA + CRBA for any fixed-base tree of hinge and slide joints
    mjcf        load_mjcf: a RigidBodyModel from an MJCF or URDF file (through MuJoCo's compiler)
    data/       the shipped robots' MJCF files, each with its source and licence

:func:`make_robot` is the one place a robot is made from a name: ``biped`` (the default; also
``paper``), the shipped MJCF robots ``two_link``, ``panda``, ``iiwa14`` and ``biped_mjcf``,
``mjcf`` with a path, and ``menagerie`` with a MuJoCo Menagerie model's name.
"""
from __future__ import annotations

from pathlib import Path

import torch

from .base import RobotModel
from .biped import BipedModel
from .mjcf import SHIPPED, data_path, load_mjcf
from .rigid_body import RigidBodyModel

ROBOTS = ("biped", "paper", "two_link", "panda", "iiwa14", "biped_mjcf", "mjcf", "menagerie")


def make_robot(name: str = "biped", path: str = "", *, dtype: torch.dtype = torch.float64,
               device: torch.device | str | None = None, damping: bool = False) -> RobotModel:
    """The robot called ``name`` (ROBOTS): the biped in closed form, a shipped MJCF robot, the
    MJCF or URDF file ``path`` (name "mjcf"), or a MuJoCo Menagerie model (name "menagerie",
    path: its directory, e.g. ``universal_robots_ur5e``; needs the mujoco-menagerie package and,
    on first use, the network). damping: keep the file's joint damping in the model."""
    if name in ("biped", "paper"):
        return BipedModel.paper(dtype=dtype, device=device)
    if name in ("two_link", "panda", "iiwa14", "biped_mjcf"):
        return load_mjcf(data_path(name.replace("_mjcf", "")), dtype=dtype, device=device, damping=damping,
                         name=name)
    if name == "mjcf":
        if not path:
            raise ValueError("robot=mjcf needs robot.path=<an MJCF or URDF file>")
        return load_mjcf(path, dtype=dtype, device=device, damping=damping)
    if name == "menagerie":
        return load_mjcf(menagerie_path(path), dtype=dtype, device=device, damping=damping, name=path)
    raise ValueError(f"unknown robot {name!r}; choose one of {list(ROBOTS)}")


def menagerie_path(model: str) -> Path:
    """The MJCF file of a MuJoCo Menagerie model (its directory name), through the
    mujoco-menagerie package (which downloads the models on first use)."""
    if not model:
        raise ValueError("robot=menagerie needs robot.path=<a Menagerie model directory, e.g. universal_robots_ur5e>")
    try:
        import mujoco_menagerie  # type: ignore[import-not-found]
    except ImportError:
        raise ImportError("robot=menagerie needs the mujoco-menagerie package (pip install mujoco-menagerie) and "
                          "network access on first use; or download the model and use robot=mjcf robot.path=...") from None
    root = Path(getattr(mujoco_menagerie, "get_path", lambda: Path(mujoco_menagerie.__file__).parent)())
    d = root / model
    stem = model.split("_", 1)[-1] if not (d / f"{model}.xml").is_file() else model
    for cand in (d / f"{model}.xml", d / f"{stem}.xml", d / "scene.xml"):
        if cand.is_file():
            return cand
    raise ValueError(f"no MJCF file found for Menagerie model {model!r} under {d}")


__all__ = ["BipedModel", "RigidBodyModel", "RobotModel", "ROBOTS", "SHIPPED", "load_mjcf", "make_robot"]
