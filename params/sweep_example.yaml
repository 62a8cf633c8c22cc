# A sweep spec for `ninode sweep` (docs/sweeps.md): two plants x two kinds x two seeds = 8 trials, each one
# controller trained at r = 1 from its plant's initial state with short settings (40 gradient steps).
#   ninode sweep params/sweep_example.yaml --out /tmp/ninode/sweep
# Plant and family files are relative to this file. A list under training is a grid axis.
plants: [plant_3mass.yaml, plant_chain_3mass_linear.yaml]
kinds: [ninode, linear_ni]
r: [1.0]
seeds: [0, 1]
training:
  steps: 40
  warmup_steps: 5
