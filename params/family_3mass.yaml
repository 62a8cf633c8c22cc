# A family of the paper's 3-mass chain (plant_sim.family): every member has the nominal chain's springs stiffened
# by factors in [1, 2] and its masses scaled by factors in [0.5, 2], one factor per entry, drawn independently.
# The family's certificate constant is the nominal chain's (its softest member): `ninode certify C --family` this.
plant_family:
  ros__parameters:
    plant: plant_3mass.yaml
    seed: 0
    scale:
      masses: [0.5, 2.0]
      k_linear: [1.0, 2.0]
