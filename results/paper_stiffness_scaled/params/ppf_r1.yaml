ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: '2673a8a2b226e956b2a2d4fc27d44cb66ab8f18776994bd1bffa4dde6aa81f36'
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
          values: [4.299830279532453, 4.257309518137012, 5.6521707938463175]
        log_omega:
          shape: [3]
          values: [3.413076049557052, 4.03032671271344, 2.8181841174550293]
        log_zeta:
          shape: [3]
          values: [-1.862634928243111, -1.6201211381716882, -0.7832629736810369]
      certificate: {eta: 2.579040203865365, gamma: 1.0, mu_hi: 1.5208608573256663, margin: 0.05297721870950389, holds: true}
      plant:
        eta: 2.579040203865365
        content_hash: '6def8791b021246c130abdcd7873ee2a31c63a711e4881993bc70337cd27b557'
        'n': 3
        stiffness: [25.0, -10.0, 0.0, -10.0, 30.0, -20.0, 0.0, -20.0, 20.0]
      metadata:
        trained_by: 'ninode experiment paper'
        r: 1.0
        seed: 0
        steps: 500
        learning_rate: 0.1
        horizon: 5000
        J: 78716.41361960027
        q_final_ratio: 8.929778588907562e-08
        best_step: 500
