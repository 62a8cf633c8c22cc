ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: '42875bb29c5ab040a149b3fdb19a81328cd7c7ffb0c92474e629bc430b69d790'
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
          values: [4.550252151331992, 4.059162742937355, 4.296969302493605]
        log_omega:
          shape: [3]
          values: [3.21310776869419, 4.252864805875855, 2.7359914096996687]
        log_zeta:
          shape: [3]
          values: [-2.030591157852214, -1.7739356404815407, -1.1277787871804044]
      certificate: {eta: 2.579040203865365, gamma: 1.0, mu_hi: 1.5155430708549023, margin: 0.05628854394323213, holds: true}
      plant:
        eta: 2.579040203865365
        content_hash: '6def8791b021246c130abdcd7873ee2a31c63a711e4881993bc70337cd27b557'
        'n': 3
        stiffness: [25.0, -10.0, 0.0, -10.0, 30.0, -20.0, 0.0, -20.0, 20.0]
      metadata:
        trained_by: 'ninode experiment paper'
        r: 2.0
        seed: 0
        steps: 500
        learning_rate: 0.1
        horizon: 5000
        J: 511011.50227533013
        q_final_ratio: 6.845238979014884e-05
        best_step: 500
