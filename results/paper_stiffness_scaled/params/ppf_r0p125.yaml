ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: '786bd66806ca4340fd5c9390520dc29542fe480e25f37c386c7943fba459697c'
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
          values: [4.643080742189563, 4.10410166620904, 5.579931931781858]
        log_omega:
          shape: [3]
          values: [3.3477930960330355, 3.9634894906418516, 3.806279288638729]
        log_zeta:
          shape: [3]
          values: [-1.5222086609143197, -2.004602933709901, 0.03618526506859239]
      certificate: {eta: 2.579040203865365, gamma: 1.0, mu_hi: 1.5206616534868491, margin: 0.053101260677295814, holds: true}
      plant:
        eta: 2.579040203865365
        content_hash: '6def8791b021246c130abdcd7873ee2a31c63a711e4881993bc70337cd27b557'
        'n': 3
        stiffness: [25.0, -10.0, 0.0, -10.0, 30.0, -20.0, 0.0, -20.0, 20.0]
      metadata:
        trained_by: 'ninode experiment paper'
        r: 0.125
        seed: 0
        steps: 500
        learning_rate: 0.1
        horizon: 5000
        J: 918.3690583615605
        q_final_ratio: 2.781919693869638e-07
        best_step: 500
