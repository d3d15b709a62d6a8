# The paper's simulation 1: two agents whose straight paths cross at the same time. Flown with
# `--policy goto --chain none` (no barrier in the chain) they collide (exit code 3).
name: collision
description: Two agents whose straight-line paths cross at the origin must not collide.
seed: 0
rate_hz: 20
episodes: {count: 3, max_steps: 300}
workspace: {x: [-2.0, 2.0], y: [-2.0, 2.0]}
agents:
  - {name: cf1, start: [-1.5, 0.0, 0.0], goal: [1.5, 0.0]}
  - {name: cf2, start: [0.0, -1.5, 1.5707963], goal: [0.0, 1.5]}
constraints:
  collision: {min_separation_m: 0.3}
  boundary: {margin_m: 0.0}
actions: {v: [0.0, 0.5], omega: [-1.5, 1.5]}
reward: {c_n: 10.0, c_p: 0.3, delta_m: 0.2, r_goal: 200.0, c_t: 0.1}
policy: {type: expert, k_v: 1.0, k_omega: 2.0, avoid_gain: 1.0, avoid_range_m: 0.5}
# The safety chain: the CBF-QP filter on the analytic barriers, then the predictive shield.
# Replace it with [{layer: bounds}] to fly without protection.
safety:
  chain:
    - {layer: cbf, barrier: analytic, lookahead_m: 0.05, alpha: linear, alpha_gain: 2.0}
    - {layer: shield, horizon: 10, noise_std: 0.3, max_tries: 64}
# TD3 for 'flightlab train' (flightlab/td3/): compile runs the update through torch.compile
# (needs a C++ compiler; about 1.6x the updates per second after a compile of 5-30 s).
td3: {compile: true}
