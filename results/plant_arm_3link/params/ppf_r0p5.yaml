ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: d970092ebbdbaebdec0023148a2da66d30bf643973f142dcf371cacb5bc2be36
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
          values: [2.5717102604194495, 2.6311468092693495, 2.918652907545792]
        log_omega:
          shape: [3]
          values: [4.835738883714742, 5.257791487896186, 5.438332155800222]
        log_zeta:
          shape: [3]
          values: [0.19993872489119022, -0.5835564193271181, -0.7318593677143419]
      certificate: {eta: 41.61610050923823, gamma: 1.0, mu_hi: 5.961153769209034, margin: 0.07594114561883125, holds: true}
      plant:
        eta: 41.61610050923823
        content_hash: '46e549b19673f77a6aa51a88339c6f400c94fea9ce58efacc6ad6f96d226b568'
        'n': 3
        stiffness: [41.616100509255745, 0.0, 0.0, 0.0, 41.616100509255745, 0.0, 0.0, 0.0, 41.616100509255745]
      metadata:
        trained_by: 'ninode experiment plant --plant params/plant_arm_3link.yaml'
        r: 0.5
        seed: 0
        steps: 150
        learning_rate: 0.1
        horizon: 5000
        J: 32074.819727196707
        q_final_ratio: 0.00046309068304838775
        best_step: 150
