ninode_controller:
  ros__parameters:
    controller:
      format_version: 2
      type: ppf
      content_hash: a195bdc3309b13ca5a465482a303d1bb6bd186c3f7c398e71e1df8b26952bc23
      config:
        'n': 3
        eta_design: 2.5790402038508526
        rho: 0.9
        omega_init: 11.0
        zeta_init: 0.5
        gain_init: 0.5
        integrator: rk4
      weights:
        gain_logit:
          shape: [3]
          values: [3.36989692844405, 3.0119349725943003, 3.8550676858066932]
        log_omega:
          shape: [3]
          values: [3.4373183941408536, 3.975002738930182, 3.1419982072469907]
        log_zeta:
          shape: [3]
          values: [-1.0619625093991316, -1.6590473592806418, -0.574695059536939]
      certificate: {eta: 2.5790402038508526, gamma: 1.0, mu_hi: 1.507651019000678, margin: 0.06120283498902945, holds: true}
      plant:
        eta: 2.5790402038508526
        content_hash: de6c8e6fef606d4e21e0949faf39ba2594ca3000ad279829ea7050c4dfedd46a
        'n': 3
        stiffness: [25.0, -10.0, 0.0, -10.0, 30.0, -20.0, 0.0, -20.0, 20.0]
      metadata:
        trained_by: 'ninode experiment plant --plant params/plant_chain_3mass_linear.yaml'
        r: 1.0
        seed: 0
        steps: 150
        learning_rate: 0.1
        horizon: 5000
        J: 65351.02383451451
        q_final_ratio: 5.911047495946019e-08
        best_step: 150
