ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: '0f6b14c05600257c2676c23eec5a1e726ae0213e9dc9fcf4e3c1fb2f12e32660'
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
          values: [0.6379225147757401, 2.29408239815197, 2.8633229725651783]
        log_omega:
          shape: [3]
          values: [3.704373267718839, 5.086495953940877, 5.478134844481063]
        log_zeta:
          shape: [3]
          values: [0.31323411785342725, -0.2920868654660356, -0.49905535283230007]
      certificate: {eta: 41.61610050923823, gamma: 1.0, mu_hi: 5.952484463144597, margin: 0.07728500443213049, holds: true}
      plant:
        eta: 41.61610050923823
        content_hash: '46e549b19673f77a6aa51a88339c6f400c94fea9ce58efacc6ad6f96d226b568'
        'n': 3
        stiffness: [41.616100509255745, 0.0, 0.0, 0.0, 41.616100509255745, 0.0, 0.0, 0.0, 41.616100509255745]
      metadata:
        trained_by: 'ninode sweep'
        seed: 0
        steps: 100
        learning_rate: 0.1
        horizon: 5000
        reading: qv
        normaliser: open_loop
        train_seconds: 32.12
        best_step: 100
        initial_positions: [1.2, -0.8, 0.6]
        initial_velocities: [0.0, 0.0, 0.0]
        J: [123936.21424813752]
        q_final_ratio: [2.416195022501415e-05]
        r: 1.0
        sweep_trial: 'plant_arm_3link-ppf-r1-s0-b4cf9d27ab'
