"""The layout of the kernel's parameter vector P and state vector X, shared by all its parts.

P holds the vehicle's constants, the scenario's physics switches and the simulated autopilot's
attitude gains; X the vehicle's state: position and velocity (NED), the body-to-NED quaternion, the
body rates and the rotor speeds.
"""

# ---- layout of the parameter vector P
P_MASS = 0
P_G = 1
P_KF = 2
P_KM = 3
P_TAU_UP = 4
P_TAU_DN = 5
P_MOTOR_LAG = 6
P_THRUST_SCALE = 7
P_DRAG = 8  # 8, 9, 10
P_ROTOR_DRAG = 11
P_OMEGA_MIN = 12
P_OMEGA_MAX = 13
P_ATT_C = 14
P_KW = 15  # 15, 16, 17
P_IMU = 18  # 18, 19, 20
P_MAX_SUB = 21
P_REACH = 22  # farthest contact point from the CoM, plus a margin for rounding, m
P_CP = 23  # 23, 24, 25: where the aerodynamic force acts (body, m)
P_LEN = 26

# ---- state vector X: position, velocity (NED), quaternion body->NED, body rates, rotor speeds
X_POS = 0
X_VEL = 3
X_Q = 6
X_W = 10
X_ROT = 13

# ---- per-step outputs Y
Y_DV_B = 0  # integral of specific force at the IMU, body, over the step (m/s)
Y_DTHETA_B = 3  # integral of body rates over the step (rad)
Y_FEXT_NED = 6  # integral of the true external force, NED (N s)
Y_MEXT_B = 9  # integral of the true external torque, body (N m s)
Y_FDRAG_NED = 12  # integral of the modelled (linear body) drag force, NED (N s)
Y_NSUB = 15  # sub-steps used
Y_FCONTACT = 16  # integral of the contact force (all obstacles), NED (N s)
Y_LEN = 19
