ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: '1b84d1d2acac47ca941c72a2a85d55b9c11532fe38533894ac1208789438417f'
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
          values: [4.299830279532444, 4.257309518137009, 5.652170793846297]
        log_omega:
          shape: [3]
          values: [3.413076049557052, 4.03032671271344, 2.8181841174550293]
        log_zeta:
          shape: [3]
          values: [-1.8626349282431116, -1.6201211381716882, -0.7832629736810369]
      certificate: {eta: 2.579040203865365, gamma: 1.0, mu_hi: 1.5208608573256663, margin: 0.05297721870950389, holds: true}
      plant:
        eta: 2.579040203865365
        content_hash: '6def8791b021246c130abdcd7873ee2a31c63a711e4881993bc70337cd27b557'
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
        train_seconds: 19.851
        best_step: 500
        initial_positions: [1.0, 2.0, 3.0]
        initial_velocities: [0.0, 0.0, 0.0]
        J: [78716.41361960032]
        q_final_ratio: [8.929778588907524e-08]
        r: 1.0
        sweep_trial: 'plant_3mass-ppf-r1-s0-e55f42e210'
