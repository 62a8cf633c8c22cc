ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: e13c5cbb3f6086e1d4d1e9cda6b365523d0c8f937bbf1af5736aa6dbe965b73e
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
          values: [2.021380717132085, 2.642072517726248, 3.0765730685223738]
        log_omega:
          shape: [3]
          values: [4.288505071582271, 5.138308236087203, 5.403270602790675]
        log_zeta:
          shape: [3]
          values: [-0.2636920004648428, -0.8191140707829158, -0.6345042332653875]
      certificate: {eta: 41.61610050923823, gamma: 1.0, mu_hi: 5.983589774616123, margin: 0.07246326360873256, holds: true}
      plant:
        eta: 41.61610050923823
        content_hash: '46e549b19673f77a6aa51a88339c6f400c94fea9ce58efacc6ad6f96d226b568'
        'n': 3
        stiffness: [41.616100509255745, 0.0, 0.0, 0.0, 41.616100509255745, 0.0, 0.0, 0.0, 41.616100509255745]
      metadata:
        trained_by: 'ninode experiment plant --plant params/plant_arm_3link.yaml'
        r: 1.0
        seed: 0
        steps: 150
        learning_rate: 0.1
        horizon: 5000
        J: 95473.84039879932
        q_final_ratio: 0.0031562523803582237
        best_step: 150
