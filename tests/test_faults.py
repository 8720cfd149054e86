"""Faults as data (rnnctl.sim.faults): binding leaves a fault as it was, noise streams, sizes and
signs, refusals."""
import pytest
import torch

from rnnctl import (ActuatorLoss, FaultSet, Friction, GaitTrajectory, MassFault,
                    SensorFault, TorqueBias, simulate)
from rnnctl.sim.faults import counter_normal, id_salt
from tests.common import DT, biped_and_pd


def test_binding_a_fault_does_not_change_it():
    f = Friction(coulomb=torch.tensor([0.5]))
    one = FaultSet([f], 1)
    FaultSet([Friction()], 8)
    eight = FaultSet([f, MassFault()], 1)
    thd = torch.ones(1, 6)
    assert one.external_torque(0.0, thd, thd, None).shape == (1, 6)
    assert not hasattr(f, "_B") and eight.faults[0] is not f


def test_two_sensor_faults_draw_different_noise():
    a, b = SensorFault(joints=(3,), noise_std=1e-3), SensorFault(joints=(3,), noise_std=1e-3)
    fs = FaultSet([a, b], 2)
    s0, s1 = fs.faults[0]._salt, fs.faults[1]._salt
    assert s0 != s1 and s0 == id_salt(a)
    seeds = torch.tensor([0, 1])
    n0, n1 = counter_normal(seeds, 5, 6, salt=s0), counter_normal(seeds, 5, 6, salt=s1)
    assert (n0 - n1).abs().min() > 0
    # Adding a fault of another type does not change the sensor's stream.
    fs2 = FaultSet([Friction(), a], 2)
    assert fs2.faults[1]._salt == s0


def test_actuator_loss_and_torque_bias_have_the_right_size_and_sign():
    fs = FaultSet([ActuatorLoss(joints=(2, 4), effectiveness=0.3, onset=0.0), TorqueBias(joints=(5,), bias=4.0)], 1)
    assert fs.actuator_gain(0.1)[0].tolist() == pytest.approx([1, 0.3, 1, 0.3, 1, 1], abs=1e-15)
    tb = fs.external_torque(0.1, torch.zeros(1, 6), torch.zeros(1, 6), None)
    assert tb.tolist() == [[0, 0, 0, 0, 4.0, 0]]  # N m, added to D + F: it opposes the actuators
    # In the loop: the applied torque is the gain times the command, so at the first step
    # (robot at rest) theta(1) moves by Ts^2 M^-1 (gain tau - C thd - G - bias).
    model, ctl = biped_and_pd()
    res = simulate(model, ctl, GaitTrajectory(), 2, 1, fs, record=("theta", "tau0"))
    th0, tau0 = res.signals["theta"][0], res.signals["tau0"][0]
    gain = fs.actuator_gain(0.0)
    M = model.mass_matrix(th0)
    rhs = gain * tau0 - model.gravity(th0) - torch.tensor([[0, 0, 0, 0, 4.0, 0]])
    want = th0 + DT**2 * torch.linalg.solve(M, rhs)
    assert torch.allclose(res.signals["theta"][1], want, rtol=0, atol=1e-13)


def test_sensor_bias_value():
    fs = FaultSet([SensorFault(joints=(2,), bias=0.01, onset=0.0)], 1)
    th = torch.full((1, 6), 0.3)
    out = fs.measure(0.0, 0, th, torch.zeros(1, dtype=torch.int64))
    assert (out - th)[0].tolist() == pytest.approx([0, 0.01, 0, 0, 0, 0], abs=1e-16)


def test_negative_friction_is_rejected():
    with pytest.raises(ValueError, match="coulomb must be >= 0"):
        FaultSet([Friction(coulomb=-1.0)], 1)
