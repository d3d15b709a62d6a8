# Plain TD3 (rl: the action bounds only) on collision and connectivity, seeds 0-2, delivering the
# averaged actor: the rl rows beside the filtered runs of sweeps/deliver-average.yaml, at the same
# budget (1,000 training episodes per run).
# flightlab sweep sweeps/deliver-average-rl.yaml   (docs/sweeps.md)
name: deliver-average-rl
description: >-
  Collision and connectivity with plain TD3 (rl), seeds 0-2; 1,000 episodes a run, delivering the
  averaged actor.
overrides:
  training.deliver: average
groups:
  - missions: [../missions/collision.yaml, ../missions/connectivity.yaml]
    arms: [rl]
    seeds: [0, 1, 2]
    episodes: [1000]
