"""build(cfg) (rnnctl.experiments.batch): seeds make different networks, and the PD rows of a
mixed batch apply no network torque."""
import torch

from rnnctl import RNNCompensator, simulate
from rnnctl.experiments.batch import build


def test_each_rollout_has_the_network_its_seed_builds_and_seeds_differ(compose_cfg):
    batch = build(compose_cfg("sweep.seeds=3", "seed=5", "rnn.init=paper", "sim.steps=10"))
    net = batch.compensator
    rnn_rows = [i for i, s in enumerate(batch.specs) if s.controller == "pd_rnn"]
    assert [batch.specs[i].seed for i in rnn_rows] == [5, 6, 7]
    for i in rnn_rows:
        lone = RNNCompensator(6, 6, 50, batch=1, init="paper", generator=torch.Generator().manual_seed(batch.specs[i].seed))
        assert torch.equal(net.W[i], lone.W[0]) and torch.equal(net.V[i], lone.V[0])
    a, b = rnn_rows[:2]
    assert not torch.equal(net.W[a], net.W[b])


def test_pd_rows_of_a_mixed_batch_apply_no_network_torque(compose_cfg):
    """With rnn.init=paper the networks output radians per step from the first step: the PD row
    must still see tauc = 0 exactly and run as if it had no compensator."""
    batch = build(compose_cfg("sweep.seeds=2", "rnn.init=paper", "sim.steps=60", "faults=paper_case1"))
    res = batch.simulate(record=("theta", "tauc", "y_hat"), progress=False, record_dtype=None)  # float64, as run
    pd = [i for i, s in enumerate(batch.specs) if s.controller == "pd"]
    assert pd == [0]
    assert torch.equal(res.signals["tauc"][:, 0], torch.zeros_like(res.signals["tauc"][:, 0]))
    assert float(res.signals["y_hat"][:, 0].abs().max()) > 1e-3  # its network does output something
    alone = simulate(batch.model, batch.controller, batch.reference, 60, 1,
                     type(batch.faults)([type(f)(**{k: getattr(f, k) for k in ("coulomb", "viscous")}) for f in
                                         batch.faults.faults], 1), None, record=("theta",))
    assert (res.signals["theta"][:, 0] - alone.signals["theta"][:, 0]).abs().max() < 1e-12
