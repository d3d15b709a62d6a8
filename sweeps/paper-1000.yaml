# The paper's table at the budget of docs/results.md: 1,000 training episodes per run.
# flightlab sweep sweeps/paper-1000.yaml   (docs/sweeps.md)
# Runs start in the order listed: the filtered arms, plain RL's first seed, then the rest.
name: paper-1000
description: >-
  The paper's three experiments at 1,000 episodes a run: collision and connectivity with the
  learned CBF (cbf), with the learned CBF and the shield (cbf+shield) and with neither (rl);
  obstacles with cbf+shield and cbf; seeds 0-2.
overrides:
  training.deliver: target   # the table of docs/results.md was made with it
groups:
  - missions: [../missions/collision.yaml, ../missions/connectivity.yaml]
    arms: [cbf, cbf+shield]
    seeds: [0, 1, 2]
    episodes: [1000]
  - missions: [../missions/obstacles.yaml]
    arms: [cbf+shield]
    seeds: [0, 1, 2]
    episodes: [1000]
  - missions: [../missions/collision.yaml, ../missions/connectivity.yaml]
    arms: [rl]
    seeds: [0]
    episodes: [1000]
  - missions: [../missions/obstacles.yaml]
    arms: [cbf]
    seeds: [0, 1, 2]
    episodes: [1000]
  - missions: [../missions/collision.yaml, ../missions/connectivity.yaml]
    arms: [rl]
    seeds: [1, 2]
    episodes: [1000]
