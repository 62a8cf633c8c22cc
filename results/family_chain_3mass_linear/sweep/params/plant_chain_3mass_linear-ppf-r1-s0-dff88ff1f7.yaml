ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: b812dfea865de874856822fdb212155f5bf8dde4b1a0e0a23496353302a0bd7f
      config:
        'n': 3
        eta_design: 2.5790402038508526
        rho: 0.9
        omega_init: 11.0
        zeta_init: 0.5
        gain_init: 0.5
        integrator: rk4
      weights:
        gain_logit:
          shape: [3]
          values: [4.66559962542965, 4.115241993345134, 5.592549326488141]
        log_omega:
          shape: [3]
          values: [3.3408997223485755, 3.96182973873226, 3.8882404620255864]
        log_zeta:
          shape: [3]
          values: [-1.5030009071626715, -2.0084787836786155, 0.10000815728496984]
      certificate: {eta: 2.5790402038508526, gamma: 1.0, mu_hi: 1.5206974863536111, margin: 0.0530789479555035, holds: true}
      plant:
        eta: 2.5790402038508526
        content_hash: de6c8e6fef606d4e21e0949faf39ba2594ca3000ad279829ea7050c4dfedd46a
        'n': 3
        stiffness: [25.0, -10.0, 0.0, -10.0, 30.0, -20.0, 0.0, -20.0, 20.0]
      metadata:
        trained_by: 'ninode sweep'
        seed: 0
        steps: 500
        learning_rate: 0.1
        horizon: 5000
        reading: qv
        normaliser: open_loop
        train_seconds: 73.611
        best_step: 500
        initial_positions: [1.0, 2.0, 3.0]
        initial_velocities: [0.0, 0.0, 0.0]
        J: [58297.555328083996]
        q_final_ratio: [3.464791234925256e-07]
        r: 1.0
        sweep_trial: 'plant_chain_3mass_linear-ppf-r1-s0-dff88ff1f7'
