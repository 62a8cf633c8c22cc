ninode_controller:
  ros__parameters:
    controller:
      format_version: 1
      kind: ppf
      content_hash: '35683a7abf9a524d83f52e136e2318aa6e1da48134e6961b8d0415528d0ec581'
      config:
        'n': 3
        eta_design: 2.579040203865365
        rho: 0.9
        omega_init: 11.0
        zeta_init: 0.5
        gain_init: 0.5
        integrator: rk4
      weights:
        gain_logit:
          shape: [3]
          values: [3.6998791803115636, 3.7319889322345325, 4.904261574657669]
        log_omega:
          shape: [3]
          values: [3.412912283625268, 4.030715569654929, 2.8074709340664254]
        log_zeta:
          shape: [3]
          values: [-1.8713131405545549, -1.6295886835534004, -0.7909921474037059]
      certificate: {eta: 2.579040203865365, gamma: 1.0, mu_hi: 1.5179103503534217, margin: 0.05481446588804295, holds: true}
      plant:
        eta: 2.579040203865365
        content_hash: '6def8791b021246c130abdcd7873ee2a31c63a711e4881993bc70337cd27b557'
        'n': 3
      metadata:
        trained_by: 'ninode train'
        seed: 2
        steps: 300
        learning_rate: 0.1
        horizon: 5000
        reading: qv
        normaliser: open_loop
        train_seconds: 27.981
        initial_positions: [1.0, 2.0, 3.0]
        initial_velocities: [0.0, 0.0, 0.0]
        J: [79489.68464560134]
        q_final_ratio: [1.6925984143340253e-08]
        r: [1.0]
