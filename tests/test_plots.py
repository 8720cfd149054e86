"""Figures (rnnctl.experiments.plots)."""
from rnnctl import GaitTrajectory, simulate
from tests.common import DT, biped_and_pd


def test_fig11_takes_the_first_20_steps_whatever_the_recording_stride():
    from rnnctl.experiments.plots import first_steps

    model, ctl = biped_and_pd()
    for every, want in ((1, list(range(1, 21))), (3, [1, 2, 3, 4, 5, 6])):  # samples k = 3, 6, ..., 18
        res = simulate(model, ctl, GaitTrajectory(), 60, 1, record=("e",), record_every=every)
        idx = first_steps(res, 20)
        assert idx == want, every
        assert [round(float(res.times[i]) / DT) for i in idx] == [i * every for i in want]
