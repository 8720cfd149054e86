"""Control: the discrete plant, the computed-torque PD law and the RNN compensator.

    plant        Eq. 10-11 on any RobotModel
    mujoco_plant MujocoPlant: MuJoCo as the true robot (plant=mujoco; exact mode = Eq. 11)
    controller   computed-torque PD and the error filter r(k)                  (Eq. 12-16)
    compensator  RNNCompensator: RTRL sensitivities, conic-sector training law  (Eq. 6-8, 20-23)
"""
