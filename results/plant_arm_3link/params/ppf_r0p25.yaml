ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: b9a2f6f22a8826a550a49e4f841ec25b8b666ed0200569f82f92250fabf376e9
      config:
        'n': 3
        eta_design: 41.61610050923823
        rho: 0.9
        omega_init: 11.0
        zeta_init: 0.5
        gain_init: 0.5
        integrator: rk4
      weights:
        gain_logit:
          shape: [3]
          values: [2.0879492223199763, 2.4540768727647193, 2.676281343691712]
        log_omega:
          shape: [3]
          values: [4.585335476211333, 5.182054844857032, 5.348539925925671]
        log_zeta:
          shape: [3]
          values: [0.6212208697568493, -0.15621744717280797, -0.6312228069509317]
      certificate: {eta: 41.61610050923823, gamma: 1.0, mu_hi: 5.919703391516281, margin: 0.08236651057456779, holds: true}
      plant:
        eta: 41.61610050923823
        content_hash: '46e549b19673f77a6aa51a88339c6f400c94fea9ce58efacc6ad6f96d226b568'
        'n': 3
        stiffness: [41.616100509255745, 0.0, 0.0, 0.0, 41.616100509255745, 0.0, 0.0, 0.0, 41.616100509255745]
      metadata:
        trained_by: 'ninode experiment plant --plant params/plant_arm_3link.yaml'
        r: 0.25
        seed: 0
        steps: 150
        learning_rate: 0.1
        horizon: 5000
        J: 10238.92583147791
        q_final_ratio: 1.4714099335177242e-05
        best_step: 150
