ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: '604cfa3666d284322dd8e7b470d4b64a2c01d01519b95c0de48f5639ecb18840'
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
          values: [4.575160690473019, 4.06403283193238, 5.533607758516831]
        log_omega:
          shape: [3]
          values: [3.3751802676007334, 3.9678153196104353, 3.373897938805829]
        log_zeta:
          shape: [3]
          values: [-1.6209288506916038, -1.998260306776674, -0.33277096191465405]
      certificate: {eta: 2.579040203865365, gamma: 1.0, mu_hi: 1.5205261716266318, margin: 0.053185623692794226, holds: true}
      plant:
        eta: 2.579040203865365
        content_hash: '6def8791b021246c130abdcd7873ee2a31c63a711e4881993bc70337cd27b557'
        'n': 3
        stiffness: [25.0, -10.0, 0.0, -10.0, 30.0, -20.0, 0.0, -20.0, 20.0]
      metadata:
        trained_by: 'ninode experiment paper'
        r: 0.25
        seed: 0
        steps: 500
        learning_rate: 0.1
        horizon: 5000
        J: 3773.397755058766
        q_final_ratio: 1.3809194310290518e-07
        best_step: 500
