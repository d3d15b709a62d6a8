# Seeds 3 and 4 of the filtered arms of collision and connectivity at the budget of
# docs/results.md (1,000 training episodes per run): with sweeps/paper-1000.yaml, five seeds.
# flightlab sweep sweeps/paper-1000-seeds-3-4.yaml   (docs/sweeps.md)
name: paper-1000-seeds-3-4
description: >-
  Collision and connectivity with the learned CBF (cbf) and with the learned CBF and the shield
  (cbf+shield), seeds 3 and 4, 1,000 episodes a run.
overrides:
  training.deliver: target   # the table of docs/results.md was made with it
groups:
  - missions: [../missions/collision.yaml, ../missions/connectivity.yaml]
    arms: [cbf, cbf+shield]
    seeds: [3, 4]
    episodes: [1000]
