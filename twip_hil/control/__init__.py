"""The robot and its control law: the paper's model (eqs. 1-4, Table 1) and the H-infinity
and LQR controllers, pure functions of the state with no I/O."""
