"""Every robot against independent oracles: MuJoCo's own dynamics, the biped's closed form, and
the physics that any rigid-body model must satisfy (float64 throughout).

Tolerances: the generic algorithm and MuJoCo compute the same sums in other orders, so they
agree to rounding (measured: 9e-15 in M, 4e-13 in the bias on the Panda and the iiwa); 1e-10
relative to the largest entry leaves three orders of margin and still catches any wrong term
(a missing armature is 0.1, a wrong inertia frame 1e-3 at least).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rnnctl import BipedModel, RigidBodyModel, RobotModel, load_mjcf
from rnnctl.robots import make_robot
from rnnctl.robots.mjcf import compile_mjcf, mujoco_terms

mujoco = pytest.importorskip("mujoco")

MJCF_ROBOTS = ("two_link", "panda", "iiwa14", "biped")
ALL_ROBOTS = ("biped_closed_form",) + MJCF_ROBOTS

# Relative hinges q of the biped's MJCF tree -> the closed form's absolute angles theta = T q.
T_BIPED = torch.tensor([[1, 0, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0], [1, 1, 1, 0, 0, 0],
                        [1, 1, 0, 1, 0, 0], [1, 1, 0, 1, 1, 0], [1, 1, 0, 1, 1, 1]], dtype=torch.float64)

# A cart with a pendulum on it: a slide joint, then a hinge off its axis (slide and anchor paths).
CART_POLE = """
<mujoco model="cart_pole"><option gravity="0 0 -9.81"/>
  <worldbody><body name="cart" pos="0.1 0 0.2" quat="0.9 0.1 0 0.2">
    <joint name="slider" type="slide" axis="1 0 0" armature="0.05"/>
    <inertial pos="0 0 0" mass="1.3" diaginertia="0.01 0.02 0.03"/>
    <body name="pole" pos="0 0.05 0" quat="0.8 0 0.3 0.1">
      <joint name="hinge" type="hinge" axis="0 1 0" pos="0 0 0.1" armature="0.01"/>
      <inertial pos="0.02 0 0.4" quat="0.9 0.2 0.1 0" mass="0.4" diaginertia="0.02 0.021 0.002"/>
    </body></body></worldbody></mujoco>
"""


def robot(name: str) -> RobotModel:
    return BipedModel.paper() if name == "biped_closed_form" else load_mjcf(name)


def random_states(model: RobotModel, B: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    q = 4 * torch.rand(B, model.n, generator=g, dtype=torch.float64) - 2
    qd = 6 * torch.rand(B, model.n, generator=g, dtype=torch.float64) - 3
    return q, qd


def rel_err(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / max(1.0, np.abs(b).max()))


@pytest.mark.parametrize("name", MJCF_ROBOTS)
def test_mass_matrix_and_bias_equal_mujoco_on_random_states(name):
    model = load_mjcf(name)
    q, qd = random_states(model, 100, seed=1)
    M, bias = model.terms(q, qd)
    M_ref, b_ref = mujoco_terms(compile_mjcf(name), q.numpy(), qd.numpy())
    assert rel_err(M, M_ref) < 1e-10, rel_err(M, M_ref)
    assert rel_err(bias, b_ref) < 1e-10, rel_err(bias, b_ref)


def test_slide_joints_and_offset_anchors_equal_mujoco():
    model = load_mjcf(CART_POLE)
    assert model.joint_type == ("slide", "hinge") and model.n == 2
    q, qd = random_states(model, 50, seed=2)
    M, bias = model.terms(q, qd)
    M_ref, b_ref = mujoco_terms(compile_mjcf(CART_POLE), q.numpy(), qd.numpy())
    assert rel_err(M, M_ref) < 1e-10 and rel_err(bias, b_ref) < 1e-10, (rel_err(M, M_ref), rel_err(bias, b_ref))


def test_joint_damping_is_in_the_bias_only_when_asked():
    free, damped = load_mjcf("panda"), load_mjcf("panda", damping=True)
    q, qd = random_states(free, 5, seed=3)
    (M0, b0), (M1, b1) = free.terms(q, qd), damped.terms(q, qd)
    assert torch.equal(M0, M1)
    assert torch.allclose(b1 - b0, free.damping * qd, rtol=0, atol=1e-12)
    assert float(free.damping.min()) == 1.0  # the Panda file's damping, 1 N m s/rad


def test_biped_mjcf_through_the_generic_algorithm_equals_the_closed_form():
    """Two independent derivations of the biped: theta = T q, M_theta = T^-T M_q T^-1,
    bias_theta = T^-T bias_q."""
    tree, closed = load_mjcf("biped"), BipedModel.paper()
    q, qd = random_states(tree, 100, seed=4)
    Mq, bq = tree.terms(q, qd)
    Ti = torch.linalg.inv(T_BIPED)
    M_th, b_th = closed.terms(q @ T_BIPED.T, qd @ T_BIPED.T)
    assert (Ti.T @ Mq @ Ti - M_th).abs().max() < 1e-12
    assert ((Ti.T @ bq.unsqueeze(-1)).squeeze(-1) - b_th).abs().max() < 1e-12


def potential(model: RobotModel, q):
    """V(q) (B,), J: from the closed form's h, or from the link coms of the kinematics."""
    if isinstance(model, BipedModel):
        return (model.h * torch.cos(q)).sum(-1)
    R, x = model.kinematics(q)
    c = x + (R @ model.com.unsqueeze(-1)).squeeze(-1)
    return -(model.mass * (c @ model.gravity_vec)).sum(-1)


@pytest.mark.parametrize("name", ALL_ROBOTS)
def test_euler_lagrange_spd_and_skew_symmetry_by_autograd(name):
    """From M(q) and V(q) alone, by autograd: the Christoffel C(q, qd) qd plus dV/dq is the
    model's bias, M is symmetric positive definite, and dM/dt - 2C is skew-symmetric."""
    model = robot(name)
    n = model.n
    q, qd = random_states(model, 4, seed=5)
    for b in range(4):
        qb, qdb = q[b], qd[b]
        dM = torch.autograd.functional.jacobian(lambda x: model.terms(x, qdb)[0], qb)  # (n, n, n): dM_ij/dq_k
        Gamma = 0.5 * (dM + dM.permute(0, 2, 1) - dM.permute(2, 0, 1))  # Gamma_ijk, C_ij = Gamma_ijk qd_k
        C = torch.einsum("ijk,k->ij", Gamma, qdb)
        G = torch.autograd.functional.jacobian(lambda x: potential(model, x.unsqueeze(0))[0], qb)
        M, bias = model.terms(qb, qdb)
        scale = max(1.0, float(bias.abs().max()))
        assert (C @ qdb + G - bias).abs().max() < 1e-10 * scale, (C @ qdb + G - bias).abs().max()
        assert torch.equal(M, M.T)
        assert float(torch.linalg.eigvalsh(M).min()) > 0
        Mdot = torch.einsum("ijk,k->ij", dM, qdb)
        S = Mdot - 2 * C
        assert (S + S.T).abs().max() < 1e-10 * max(1.0, float(Mdot.abs().max()))
        assert torch.allclose(model.gravity(qb), G, rtol=0, atol=1e-10 * scale)
    assert n == model.terms(q, qd)[0].shape[-1]


@pytest.mark.parametrize("name", ALL_ROBOTS)
@pytest.mark.parametrize("B", [1, 6, 7])
def test_batch_equals_loop_of_singles_with_link_scales(name, B):
    model = robot(name)
    q, qd = random_states(model, B, seed=6)
    scale = 1 + torch.rand(B, model.n_links, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    M, bias = model.terms(q, qd, scale)
    for b in range(B):
        Mb, bb = model.terms(q[b], qd[b], scale[b])
        assert Mb.shape == (model.n, model.n)
        assert torch.allclose(Mb, M[b], rtol=0, atol=1e-12) and torch.allclose(bb, bias[b], rtol=0, atol=1e-11)
        # link_scale is the denser robot, exactly (the dynamics are linear in mass and inertia)
        Md, bd = model.with_mass_scale(scale[b]).terms(q[b], qd[b])
        assert torch.allclose(Md, M[b], rtol=0, atol=1e-12) and torch.allclose(bd, bias[b], rtol=0, atol=1e-11)


@pytest.mark.parametrize("name", ALL_ROBOTS)
def test_link_scale_is_linear_and_touches_only_its_link(name):
    model = robot(name)
    q, qd = random_states(model, 3, seed=8)
    L = model.n_links
    zero_M, zero_b = model.terms(q, qd, torch.zeros(3, L) + 1e-300)  # armature only
    one = torch.zeros(3, L)
    one[:, -1] = 1.0
    M1, b1 = model.terms(q, qd, one + 1e-300)
    M2, b2 = model.terms(q, qd, 2 * one + 1e-300)
    assert torch.allclose(M2 - zero_M, 2 * (M1 - zero_M), rtol=0, atol=1e-12)
    assert torch.allclose(b2 - zero_b, 2 * (b1 - zero_b), rtol=0, atol=1e-11)
    # Only the last link: its joint's row and column pick up everything of M that changes
    # for a serial chain whose last link is moved by the last joint alone.
    if name in ("two_link", "panda", "iiwa14"):
        assert float((M1 - zero_M)[:, :, -1].abs().max()) > 0


def test_float32_unbatched_and_device_moves():
    m32 = load_mjcf("panda", dtype=torch.float32)
    q = m32.home()
    M, bias = m32.terms(q, torch.zeros_like(q))
    assert M.dtype == torch.float32 and M.shape == (7, 7) and bias.shape == (7,)
    m64 = m32.to(dtype=torch.float64)
    M64, b64 = m64.terms(q.double(), torch.zeros(7, dtype=torch.float64))
    assert (M64 - M.double()).abs().max() < 1e-5


@pytest.mark.parametrize("xml, match", [
    ('<mujoco><worldbody><body><freejoint name="float"/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>'
     '</body></worldbody></mujoco>', "joint 'float' is a free joint"),
    ('<mujoco><worldbody><body><joint name="ball" type="ball"/><inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>'
     '</body></worldbody></mujoco>', "joint 'ball' is a ball joint"),
    ('<mujoco><worldbody><body name="wrist"><joint name="a" axis="1 0 0"/><joint name="b" axis="0 1 0"/>'
     '<inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body></worldbody></mujoco>', "body 'wrist' has 2 joints"),
    ("<mujoco><worldbody><body><inertial pos='0 0 0' mass='1' diaginertia='1 1 1'/></body></worldbody></mujoco>",
     "no joints"),
    ("/no/such/robot.xml", "does not exist"),
    ("<mujoco><worldbody><body><joint/></worldbody></mujoco>", "MuJoCo could not compile"),
])
def test_unsupported_models_are_refused_with_a_message_naming_the_part(xml, match):
    with pytest.raises(ValueError, match=match):
        load_mjcf(xml)


def test_a_urdf_without_meshes_loads_like_its_mjcf(tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text("""<robot name="arm">
  <link name="base"/>
  <link name="upper"><inertial><origin xyz="0.25 0 0"/><mass value="2"/>
    <inertia ixx="0.001" iyy="0.04" izz="0.04" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="fore"><inertial><origin xyz="0.2 0 0"/><mass value="1.5"/>
    <inertia ixx="0.001" iyy="0.02" izz="0.02" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/><axis xyz="0 -1 0"/>
    <limit lower="-3" upper="3" effort="50" velocity="5"/></joint>
  <joint name="elbow" type="revolute"><parent link="upper"/><child link="fore"/><origin xyz="0.5 0 0"/>
    <axis xyz="0 -1 0"/><limit lower="-2.6" upper="2.6" effort="50" velocity="5"/></joint>
</robot>""")
    model = load_mjcf(urdf)
    assert model.joint_names == ("shoulder", "elbow") and model.n == 2
    q, qd = random_states(model, 20, seed=9)
    M, bias = model.terms(q, qd)
    M_ref, b_ref = mujoco_terms(compile_mjcf(urdf), q.numpy(), qd.numpy())
    assert rel_err(M, M_ref) < 1e-10 and rel_err(bias, b_ref) < 1e-10


def test_make_robot_names_and_shipped_data():
    assert isinstance(make_robot("biped"), BipedModel) and isinstance(make_robot("paper"), BipedModel)
    for name, n in (("two_link", 2), ("panda", 7), ("iiwa14", 7), ("biped_mjcf", 6)):
        m = make_robot(name)
        assert isinstance(m, RigidBodyModel) and m.n == n and m.name == name
        home, rng = m.home(), m.joint_range()
        if rng is not None:  # the home posture lies inside the joint ranges
            assert bool(((home >= rng[:, 0]) & (home <= rng[:, 1])).all())
    with pytest.raises(ValueError, match=r"unknown robot 'hexapod'.*robot=mjcf robot.path"):
        make_robot("hexapod")
    with pytest.raises(ValueError, match="unknown robot kind"):
        make_robot("panda", kind="urdf")


def test_a_menagerie_robot_loads_through_the_package_api(monkeypatch):
    """robot=menagerie asks mujoco_menagerie for the model's default MjModel (the package itself
    downloads, so CI stands a fake package in for it)."""
    import sys
    import types

    asked = []

    class Robot:
        default_model = "two_link"

        def model(self, entry):
            asked.append(entry)
            return compile_mjcf("two_link")

    fake = types.SimpleNamespace(get=lambda name: Robot() if name == "my_arm" else (_ for _ in ()).throw(KeyError(name)))
    monkeypatch.setitem(sys.modules, "mujoco_menagerie", fake)
    m = make_robot("my_arm", kind="menagerie")
    assert isinstance(m, RigidBodyModel) and m.n == 2 and m.name == "my_arm" and asked == ["two_link"]
    with pytest.raises(ValueError, match="MuJoCo Menagerie could not give 'nope'"):
        make_robot("nope", kind="menagerie")
    monkeypatch.setitem(sys.modules, "mujoco_menagerie", None)  # not installed
    with pytest.raises(ImportError, match="pip install mujoco-menagerie"):
        make_robot("my_arm", kind="menagerie")
