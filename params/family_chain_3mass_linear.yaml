# A family of the 3-mass chain written as MJCF (plant_chain_3mass_linear.yaml): the MJCF counterpart of
# family_3mass.yaml. Every body's mass scaled by a factor in [0.5, 2], the wall spring (joint 1's stiffness) and the
# two tendon springs by factors in [1, 2]; one factor per body / joint / tendon, drawn independently from the seed.
# The model has no gravity, so its weakest corner (springs x 1) is the nominal chain: a design certified for the
# nominal plant is certified for every member (`ninode certify C --family` this).
plant_family:
  ros__parameters:
    plant: plant_chain_3mass_linear.yaml
    seed: 0
    scale:
      masses: [0.5, 2.0]
      joint_stiffness: [1.0, 2.0]
      tendon_stiffness: [1.0, 2.0]
