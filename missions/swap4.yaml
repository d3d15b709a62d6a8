# Four agents in a column swap sides: every straight path crosses the others near the centre.
# Collision avoidance and a loose all-pairs connectivity limit are enforced.
name: swap4
description: Four agents swap sides through the centre without colliding or losing each other.
seed: 0
rate_hz: 20
episodes: {count: 2, max_steps: 400}
workspace: {x: [-2.0, 2.0], y: [-2.0, 2.0]}
agents:
  - {name: cf1, start: [-1.5, 0.9, 0.0], goal: [1.5, -0.9]}
  - {name: cf2, start: [-1.5, 0.3, 0.0], goal: [1.5, -0.3]}
  - {name: cf3, start: [-1.5, -0.3, 0.0], goal: [1.5, 0.3]}
  - {name: cf4, start: [-1.5, -0.9, 0.0], goal: [1.5, 0.9]}
constraints:
  collision: {min_separation_m: 0.3}
  connectivity: {max_separation_m: 3.0}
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
