# The four-agent swap with the learned CBF and the shield, seed 0, 400 training episodes
# (about 20 minutes of CPU on one core here).
# flightlab sweep sweeps/swap4-400.yaml   (docs/sweeps.md)
name: swap4-400
description: >-
  Four agents swap places through the learned CBF and the shield (cbf+shield), seed 0,
  400 episodes: the scaling row of docs/results.md.
groups:
  - missions: [../missions/swap4.yaml]
    arms: [cbf+shield]
    seeds: [0]
    episodes: [400]
