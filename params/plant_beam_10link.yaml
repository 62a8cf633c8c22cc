# A 10-link flexible beam (params/beam_10link.xml), started bent into an arc (0.15 rad at every joint).
plant:
  ros__parameters:
    model:
      mjcf: beam_10link.xml
      initial_positions: [0.15, 0.15, 0.15, 0.15, 0.15, 0.15, 0.15, 0.15, 0.15, 0.15]
