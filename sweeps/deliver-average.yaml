# The filtered arms of collision and connectivity (seeds 0-4) and of obstacles (seeds 0-2) with
# training.deliver: average (the actor's weights averaged over about one flight batch,
# flightlab/td3/average.py), at the budget of docs/results.md: 1,000 training episodes per run.
# Against the same runs with training.deliver: target (sweeps/paper-1000.yaml,
# sweeps/paper-1000-seeds-3-4.yaml).
# flightlab sweep sweeps/deliver-average.yaml   (docs/sweeps.md)
name: deliver-average
description: >-
  Collision and connectivity with the learned CBF (cbf) and with the learned CBF and the shield
  (cbf+shield), seeds 0-4, and obstacles with both, seeds 0-2; 1,000 episodes a run,
  delivering the averaged actor.
overrides:
  training.deliver: average
groups:
  - missions: [../missions/collision.yaml, ../missions/connectivity.yaml]
    arms: [cbf, cbf+shield]
    seeds: [0, 1, 2]
    episodes: [1000]
  - missions: [../missions/collision.yaml, ../missions/connectivity.yaml]
    arms: [cbf, cbf+shield]
    seeds: [3, 4]
    episodes: [1000]
  - missions: [../missions/obstacles.yaml]
    arms: [cbf, cbf+shield]
    seeds: [0, 1, 2]
    episodes: [1000]
