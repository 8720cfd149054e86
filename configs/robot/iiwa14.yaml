# KUKA LBR iiwa 14, 7 joints (rnnctl/robots/data/iiwa14.xml: Menagerie's inertial data, BSD-3-Clause).
kind: mjcf
name: iiwa14
path: ""
damping: false
home: [0.0, 0.785398, 0.0, -1.5708, 0.0, 0.0, 0.0]  # rad, the file's home keyframe
gait_amplitude: [0.4, 0.3, 0.3, 0.4, 0.4, 0.4, 0.4]  # rad, inside every joint's range
gait_period: 2.5  # s
omega_n: 20.0  # rad/s
# The file has no armature and a wrist inertia of 1e-3 kg m^2: the paper's 2 N m s/rad of viscous
# friction would make explicit Eq. 11 unstable at Ts = 5 ms (Ts v / lambda_min(M) = 11 > 2).
friction_coulomb: 0.05  # N m
friction_viscous: 0.05  # N m s/rad: Ts v / lambda_min(M) = 0.28
mass_scale: []
