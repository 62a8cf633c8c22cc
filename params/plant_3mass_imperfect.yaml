# The paper's 3-mass chain (params/plant_3mass.yaml) as a real bench would give it: a noisy, quantised, late position
# sensor, actuators that saturate, and a small mass on a spring hanging off mass 3 that the controller cannot see.
# plant_sim.imperfections has the equations; `ninode robustness --plant` sweeps each one.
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
    imperfections:
      seed: 7
      noise_std: 0.001            # m, every joint
      resolution: 0.0001          # m: a 10 um encoder
      delay_steps: 1              # one sample late
      force_saturation: 30.0      # N, every joint
      hidden_mode:
        joint: mass_3
        mass: 0.005               # kg
        stiffness: 50.0           # N/m: 100 rad/s, above the chain's modes
        damping: 0.01             # N s/m
