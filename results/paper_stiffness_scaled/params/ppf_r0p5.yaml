ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: a163b4fcbfc0999ab84447e467189941f2c995aae728846f66a0f191697575eb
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
          values: [4.461697754673626, 4.05310361693849, 5.581244213888876]
        log_omega:
          shape: [3]
          values: [3.3975341359814855, 3.978731709675024, 2.942088529507935]
        log_zeta:
          shape: [3]
          values: [-1.695904310614359, -1.9332505250340966, -0.7330416405696764]
      certificate: {eta: 2.579040203865365, gamma: 1.0, mu_hi: 1.520665401295456, margin: 0.053098926959445514, holds: true}
      plant:
        eta: 2.579040203865365
        content_hash: '6def8791b021246c130abdcd7873ee2a31c63a711e4881993bc70337cd27b557'
        'n': 3
        stiffness: [25.0, -10.0, 0.0, -10.0, 30.0, -20.0, 0.0, -20.0, 20.0]
      metadata:
        trained_by: 'ninode experiment paper'
        r: 0.5
        seed: 0
        steps: 500
        learning_rate: 0.1
        horizon: 5000
        J: 16011.840707004038
        q_final_ratio: 1.1605258591639733e-07
        best_step: 500
