ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: '2db237bcf9f4f49b5a441cea553f44d183d7a74e00a99b6f5d535d22920685a6'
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
          values: [2.6325565483873885, 2.1537254117191718, 1.3374255391364653]
        log_omega:
          shape: [3]
          values: [4.114550212134972, 3.204372659524634, 2.8151085410087906]
        log_zeta:
          shape: [3]
          values: [-1.6864429482370304, -2.156659079782606, -1.1683373636055556]
      certificate: {eta: 2.579040203865365, gamma: 1.0, mu_hi: 1.471547565930797, margin: 0.08368404514034389, holds: true}
      plant:
        eta: 2.579040203865365
        content_hash: '6def8791b021246c130abdcd7873ee2a31c63a711e4881993bc70337cd27b557'
        'n': 3
        stiffness: [25.0, -10.0, 0.0, -10.0, 30.0, -20.0, 0.0, -20.0, 20.0]
      metadata:
        trained_by: 'ninode experiment paper'
        r: 4.0
        seed: 0
        steps: 500
        learning_rate: 0.1
        horizon: 5000
        J: 6658337.765044489
        q_final_ratio: 0.0005029875019739849
        best_step: 500
