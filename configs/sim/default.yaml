# The paper's run: 1000 steps of Ts = 5 ms. Units and ranges: rnnctl/experiments/config.py (SimConfig).
steps: 1000
dt: 0.005
device: cpu
dtype: float64
threads: auto  # one intra-op thread below 256 rollouts; see rnnctl/sim/threads.py
compile: auto  # torch.compile the step where it pays (long runs of small batches); see rnnctl/sim/compiled.py
scan_chunk: null  # with the scan, rollouts per call of its compiled program (null: the measured default); rnnctl/sim/scan.py
scan_unroll: null  # with the scan, steps per iteration of its loop (null: 1; 2: faster from 32 rollouts, a longer compile)
scan_package: false  # with the scan, its program from an AOTInductor package on disk (rnnctl/sim/package.py)
scan_replay: auto  # with the scan, its blocks as the recorded kernels of one iteration from a C++ loop (rnnctl/sim/replay.py); auto: where the step has no matrix products
record: [theta, theta_d, e, tau0, tauc, y_hat, r, d, alpha, guard_count]
record_every: 1
record_dtype: float32  # of rollout.npz and checkpoints; the metrics are computed in sim.dtype
angle_bound: 100.0
velocity_bound: 1000.0
recovery_tol: 0.01
failure_tol: 0.3
progress: null
checkpoint_every: 0
