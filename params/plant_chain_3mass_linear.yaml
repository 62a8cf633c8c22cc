# The linear part of the paper's 3-mass chain as MJCF (params/chain_3mass_linear.xml), q0 = (1, 2, 3) m.
plant:
  ros__parameters:
    model:
      mjcf: chain_3mass_linear.xml
      initial_positions: [1.0, 2.0, 3.0]
