# The paper's table at the paper's own length: 10,000 training episodes per run.
# flightlab sweep sweeps/paper-10000.yaml   (docs/sweeps.md)
name: paper-10000
description: >-
  The paper's three experiments at 10,000 episodes a run: collision and connectivity with the
  learned CBF (cbf), with the learned CBF and the shield (cbf+shield) and with neither (rl);
  obstacles with cbf+shield and cbf; seeds 0-2.
groups:
  - missions: [../missions/collision.yaml, ../missions/connectivity.yaml]
    arms: [cbf, cbf+shield]
    seeds: [0, 1, 2]
    episodes: [10000]
  - missions: [../missions/obstacles.yaml]
    arms: [cbf+shield, cbf]
    seeds: [0, 1, 2]
    episodes: [10000]
  - missions: [../missions/collision.yaml, ../missions/connectivity.yaml]
    arms: [rl]
    seeds: [0, 1, 2]
    episodes: [10000]
