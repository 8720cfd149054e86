"""Reference trajectories (rnnctl.sim.trajectory)."""
import numpy as np

from rnnctl import FileTrajectory
from tests.common import DT


def test_file_trajectory_values_equal_numpy_interpolation(tmp_path):
    t = np.array([0.0, 0.013, 0.05, 0.2, 0.41])
    q = np.random.default_rng(0).normal(size=(5, 6))
    f = tmp_path / "traj.csv"
    np.savetxt(f, np.column_stack((t, q)), delimiter=",", header="t,q1,q2,q3,q4,q5,q6")
    table = FileTrajectory(str(f)).table(60, DT)
    ts = np.arange(-1, 61) * DT
    ts[0] = 0.0
    want = np.stack([np.interp(ts, t, q[:, j]) for j in range(6)], -1)
    assert np.abs(table.numpy() - want).max() < 1e-15
