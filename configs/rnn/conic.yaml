# The paper's RNN (24 inputs, 50 hidden, 6 outputs) trained by Eq. 22-23.
hidden: 50
lam: 1.0
beta: 0.8
law: conic
lr: 0.1
init: zero_output
input: theta
truncate: false
train_w: false
lr_w: 0.0
guard_tol: 1.0e-3
rate_scale: 2.0
bracket_max: null
