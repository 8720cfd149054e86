"""Your own robot from an MJCF string through rnnctl's loop: faults, seeds, PD against PD+RNN.

    pip install -e ".[mujoco]" && python examples/own_robot.py
"""
import torch

import rnnctl

ARM = """<mujoco model="my_arm"><option gravity="0 0 -9.81"/><worldbody>
  <body name="upper"><joint name="shoulder" axis="0 -1 0" range="-3 3"/>
    <inertial pos="0.2 0 0" mass="2" diaginertia="0.001 0.03 0.03"/>
    <body name="fore" pos="0.4 0 0"><joint name="elbow" axis="0 -1 0" range="-2.5 2.5"/>
      <inertial pos="0.15 0 0" mass="1" diaginertia="0.001 0.01 0.01"/></body></body>
</worldbody></mujoco>"""


def run(seeds: int = 8, steps: int = 600):
    arm = rnnctl.load_mjcf(ARM)  # a RigidBodyModel: n = 2 joints, links ("upper", "fore")
    ctl = rnnctl.ComputedTorquePD.from_frequency(arm, 0.005, omega_n=20.0)
    traj = rnnctl.GaitTrajectory(theta0=(-0.3, 0.6), amplitude=(0.5, 0.6), period=2.0)  # rad, s
    faults = [rnnctl.Friction(coulomb=0.5, viscous=2.0),  # N m, N m s/rad on every joint
              rnnctl.MassFault(links=("fore",), factor=2.0, onset=1.5)]  # a payload at 1.5 s
    B = 2 * seeds  # rollouts 0..seeds-1: PD alone; seeds..2 seeds-1: PD+RNN, one weight seed each
    net = rnnctl.RNNCompensator(arm.n, arm.n, 50, batch=B, beta=0.5, dtype=arm.dtype,
                                generator=[torch.Generator().manual_seed(s) for s in range(B)])
    res = rnnctl.simulate(arm, ctl, traj, steps, B, rnnctl.FaultSet(faults, B, robot=arm), net,
                          use_rnn=torch.arange(B) >= seeds, seeds=range(B), record=())
    mse = torch.tensor([m["mse"] for m in res.metrics])
    return mse[:seeds].median().item(), mse[seeds:].median().item()


if __name__ == "__main__":
    pd, rnn = run()
    print(f"my_arm, MSE median over 8 seeds: PD {pd:.3e} rad^2, PD+RNN {rnn:.3e} rad^2")
