# A family of the 3-link series-elastic arm (plant_arm_3link.yaml): every link's mass and inertia scaled by a factor
# in [0.5, 2] (a payload), every joint spring by a factor in [0.8, 1.2] (ageing); one factor per body / joint, drawn
# independently from the seed. (joint_damping: [low, high] would scale the joint damping; the nominal arm has none.)
# Its certificate constants are proved at the weakest corner (joint springs x 0.8, masses x 2): plant_sim.family.
plant_family:
  ros__parameters:
    plant: plant_arm_3link.yaml
    seed: 0
    scale:
      masses: [0.5, 2.0]
      joint_stiffness: [0.8, 1.2]
