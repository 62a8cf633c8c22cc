# A planar 3-link series-elastic arm hanging under gravity (params/arm_3link.xml), started from a large swing.
plant:
  ros__parameters:
    model:
      mjcf: arm_3link.xml
      initial_positions: [1.2, -0.8, 0.6]
      initial_velocities: [0.0, 0.0, 0.0]
