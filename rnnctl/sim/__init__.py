"""Simulation: faults, reference trajectories, the closed loop, its driver and its metrics.

    faults      friction, mass, nonlinear, actuator, bias and sensor faults as data  (Eq. 35-36)
    trajectory  reference trajectories theta_d(t)
    loop        ClosedLoop.step: one step of the batched closed loop (Steps 1-6), LoopState
    rollout     simulate(): the driver (recording, metrics, checkpoints, progress)
    compiled    CompiledStep: the same step compiled by torch.compile (sim.compile)
    scan        ScanBlock: blocks of steps as one compiled scan each (sim.compile=scan, experimental)
    metrics     MSE per segment, recovery time, failure labels, group statistics
    threads     the intra-op thread policy (sim.threads=auto)
"""
