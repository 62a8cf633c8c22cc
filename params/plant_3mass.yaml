# The paper's 3-mass chain: wall - k1 - m1 - k2 - m2 - k3 - m3, spring force k_linear*d + k_cubic*d^3.
# Initial state q0 = r*(1, 2, 3) m with r = 1.
plant:
  ros__parameters:
    chain:
      masses: [0.02, 0.01, 0.03]
      k_linear: [15.0, 10.0, 20.0]
      k_cubic: [5.0, 2.0, 3.0]
      damping: [0.0, 0.0, 0.0]
      timestep: 0.002
      initial_positions: [1.0, 2.0, 3.0]
      initial_velocities: [0.0, 0.0, 0.0]
