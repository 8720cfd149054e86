"""Load a robot from an MJCF (or URDF) file into a :class:`~rnnctl.robots.rigid_body.RigidBodyModel`.

MuJoCo's compiler reads the file (so includes, defaults, ``childclass``, URDF and the inertias
it derives all mean what they mean in MuJoCo); rnnctl then copies the compiled model's fields
into torch tensors, and the dynamics are torch from there on. ``mujoco`` is needed only here.

Shipped robots (``rnnctl/robots/data/``, each file names its source and licence): ``two_link``
(a planar arm), ``panda`` (Franka Emika Panda) and ``iiwa14`` (KUKA LBR iiwa 14), mesh-free
files with the published inertial data, and ``biped`` (the paper's biped as a 6-hinge tree, for
checking the closed form against the generic algorithm).
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import torch

from .rigid_body import HINGE, SLIDE, RigidBodyModel

SHIPPED = ("two_link", "panda", "iiwa14", "biped")  # files in data/


def data_path(name: str) -> Path:
    """The path of a shipped robot's MJCF file (``SHIPPED``)."""
    if name not in SHIPPED:
        raise ValueError(f"no shipped robot {name!r}; shipped: {list(SHIPPED)}")
    return Path(str(resources.files("rnnctl.robots") / "data" / f"{name}.xml"))


def _import_mujoco():
    try:
        import mujoco
    except ImportError:
        raise ImportError("loading an MJCF robot needs the mujoco package: pip install -e \".[mujoco]\" "
                          "(or pip install 'mujoco>=3.3')") from None
    return mujoco


def compile_mjcf(source):
    """The compiled ``mujoco.MjModel`` of a file path, a shipped robot's name, an XML string, or
    an MjModel itself."""
    mujoco = _import_mujoco()
    if isinstance(source, mujoco.MjModel):
        return source
    if isinstance(source, str) and source.lstrip().startswith("<"):
        try:
            return mujoco.MjModel.from_xml_string(source)
        except ValueError as err:
            raise ValueError(f"MuJoCo could not compile the XML string: {str(err).strip().splitlines()[0]}") from None
    path = Path(source)
    if not path.is_file() and isinstance(source, str) and source in SHIPPED:
        path = data_path(source)
    if not path.is_file():
        raise ValueError(f"robot file {str(source)!r} does not exist; give an MJCF or URDF file, or one of the "
                         f"shipped robots {list(SHIPPED)}")
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as err:
        raise ValueError(f"MuJoCo could not compile {path}: {str(err).strip().splitlines()[0]}") from None


def load_mjcf(source: str | Path, *, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None,
              damping: bool = False, name: str | None = None, home: str | None = "home") -> RigidBodyModel:
    """A RigidBodyModel from an MJCF or URDF file, a shipped robot's name, an XML string or a
    compiled ``mujoco.MjModel``.

    Args:
        damping: include the joints' damping in the model's bias (the nominal model a
            controller uses usually does not know it).
        name: the robot's name in messages and figures (default: the file's model name).
        home: the keyframe whose qpos is the robot's home posture (used by default
            trajectories; None, or no such keyframe: qpos0, clipped into the joint ranges).

    Raises ValueError, naming the joint or body, for what RigidBodyModel does not support:
    free and ball joints, more than one joint in a body, gravity compensation.
    """
    mujoco = _import_mujoco()
    m = compile_mjcf(source)

    def nm(obj, i):
        return mujoco.mj_id2name(m, obj, i) or f"{'body' if obj == mujoco.mjtObj.mjOBJ_BODY else 'joint'}{i}"

    BODY, JOINT = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_JOINT
    types = {int(mujoco.mjtJoint.mjJNT_HINGE): HINGE, int(mujoco.mjtJoint.mjJNT_SLIDE): SLIDE}
    for j in range(m.njnt):
        if int(m.jnt_type[j]) not in types:
            kind = {int(mujoco.mjtJoint.mjJNT_FREE): "free", int(mujoco.mjtJoint.mjJNT_BALL): "ball"}.get(
                int(m.jnt_type[j]), str(m.jnt_type[j]))
            raise ValueError(f"joint {nm(JOINT, j)!r} is a {kind} joint; rnnctl's RigidBodyModel supports fixed-base "
                             "trees of hinge and slide joints only")
    for b in range(1, m.nbody):
        if m.body_jntnum[b] > 1:
            js = [nm(JOINT, m.body_jntadr[b] + k) for k in range(m.body_jntnum[b])]
            raise ValueError(f"body {nm(BODY, b)!r} has {m.body_jntnum[b]} joints {js}; RigidBodyModel supports one "
                             "joint per body (split them into bodies of their own, with massless inertials)")
        gravcomp = float(m.body_gravcomp[b]) if hasattr(m, "body_gravcomp") else 0.0
        if gravcomp != 0.0:
            raise ValueError(f"body {nm(BODY, b)!r} has gravcomp={gravcomp:g}; RigidBodyModel does not model "
                             "gravity compensation (remove it from the file)")
    if m.njnt == 0:
        raise ValueError("the model has no joints: nothing to control")

    # Bodies that move: a joint in the body or above it. The others are welded to the world
    # and drop out (their pose is folded into their moving children's offsets).
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # at qpos0: the world poses of the welded bodies
    keep = moving_bodies(m)
    index = {b: i for i, b in enumerate(keep)}
    parent, pos, quat, joint = [], [], [], []
    for b in keep:
        p = int(m.body_parentid[b])
        if p in index:
            parent.append(index[p])
            pos.append(m.body_pos[b].copy())
            quat.append(m.body_quat[b].copy())
        else:  # its parent is welded to the world: fold the parent's world pose in
            parent.append(-1)
            Rp = d.xmat[p].reshape(3, 3)
            pos.append(d.xpos[p] + Rp @ m.body_pos[b])
            q = np.zeros(4)
            mujoco.mju_mulQuat(q, d.xquat[p], m.body_quat[b])
            quat.append(q)
        joint.append(int(m.body_jntadr[b]) if m.body_jntnum[b] == 1 else -1)
    # Joints in MuJoCo's order (one dof each), so q is MuJoCo's qpos.
    jt = [types[int(m.jnt_type[j])] for j in range(m.njnt)]
    R_i = np.stack([_quat_np(m.body_iquat[b]) for b in keep])
    inertia = R_i @ np.stack([np.diag(m.body_inertia[b]) for b in keep]) @ R_i.transpose(0, 2, 1)
    dof = [int(m.jnt_dofadr[j]) for j in range(m.njnt)]
    qadr = [int(m.jnt_qposadr[j]) for j in range(m.njnt)]
    limited = np.asarray(m.jnt_limited, dtype=bool) if hasattr(m, "jnt_limited") else np.zeros(m.njnt, bool)
    rng = np.where(limited[:, None], m.jnt_range, np.array([-np.inf, np.inf]))
    home_q = None
    if home is not None:
        kid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, home)
        if kid >= 0:
            home_q = m.key_qpos[kid][qadr]
    if home_q is None:
        home_q = np.clip(m.qpos0[qadr], rng[:, 0], rng[:, 1])
    gravity = m.opt.gravity.copy()
    if m.opt.disableflags & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY):
        gravity[:] = 0.0

    def t(x):
        return torch.as_tensor(np.asarray(x, dtype=np.float64), dtype=dtype, device=device)

    model_name = name or _model_name(m) or (Path(str(source)).stem if isinstance(source, (str, Path)) and
                                             not str(source).lstrip().startswith("<") else "mjcf")
    return RigidBodyModel(
        parent=tuple(parent), pos=t(pos), quat=t(quat), joint=tuple(joint), joint_type=tuple(jt),
        axis=t(m.jnt_axis), anchor=t(m.jnt_pos), qpos0=t(m.qpos0[qadr]), mass=t(m.body_mass[keep]),
        com=t(m.body_ipos[keep]), inertia=t(inertia), armature=t(m.dof_armature[dof]),
        damping=t(m.dof_damping[dof]), gravity_vec=t(gravity),
        joint_names=tuple(nm(JOINT, j) for j in range(m.njnt)), link_names=tuple(nm(BODY, b) for b in keep),
        name=model_name, range_=t(rng) if limited.any() else None, home_=t(home_q), include_damping=damping)


def moving_bodies(m) -> list[int]:
    """The MuJoCo body ids of a compiled model's links as RigidBodyModel numbers them: the
    bodies with a joint in them or above them, in MuJoCo's order (the others are welded to
    the world and drop out)."""
    moving = [False] * m.nbody
    for b in range(1, m.nbody):
        moving[b] = bool(m.body_jntnum[b] > 0) or moving[m.body_parentid[b]]
    return [b for b in range(1, m.nbody) if moving[b]]


def mujoco_terms(source, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's own M (``mj_fullM``) and bias (``qfrc_bias``) of a model at states q, qd (T, n),
    float64: the independent oracle RigidBodyModel is checked against (tests/test_robots.py,
    scripts/robot_oracles.py)."""
    mujoco = _import_mujoco()
    m = compile_mjcf(source)
    d = mujoco.MjData(m)
    Ms, bs = [], []
    for qi, qdi in zip(np.atleast_2d(q), np.atleast_2d(qd)):
        d.qpos[:], d.qvel[:] = qi, qdi
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        try:
            mujoco.mj_fullM(m, d, M)  # mujoco >= 4
        except TypeError:
            mujoco.mj_fullM(m, M, d.qM)  # mujoco 3.x
        Ms.append(M)
        bs.append(d.qfrc_bias.copy())
    return np.stack(Ms), np.stack(bs)


def _model_name(m) -> str | None:
    """The <mujoco model="..."> name of a compiled model (MuJoCo keeps it in m.names at 0)."""
    try:
        return bytes(m.names).split(b"\0", 1)[0].decode() or None
    except Exception:
        return None


def _quat_np(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
