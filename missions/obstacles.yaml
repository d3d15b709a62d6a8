# The paper's experiment: two Crazyflies among three static obstacles, with collision avoidance and
# connectivity (<= 1.5 m) both enforced. Each straight path runs through an obstacle.
name: obstacles
description: Two agents among three static obstacles, avoiding collision and staying connected.
seed: 0
rate_hz: 20
episodes: {count: 3, max_steps: 400}
workspace: {x: [-2.0, 2.0], y: [-1.5, 1.5]}
agents:
  - {name: cf1, start: [-1.6, 0.4, 0.0], goal: [1.6, 0.4], uri: "radio://0/80/2M/E7E7E7E701"}
  - {name: cf2, start: [-1.6, -0.4, 0.0], goal: [1.6, -0.4], uri: "radio://0/80/2M/E7E7E7E702"}
obstacles:
  - {centre: [-0.6, 0.4], radius_m: 0.25}
  - {centre: [0.6, -0.4], radius_m: 0.25}
  - {centre: [0.0, 0.0], radius_m: 0.15}
constraints:
  collision: {min_separation_m: 0.3}
  connectivity: {max_separation_m: 1.5}
  obstacle: {clearance_m: 0.1}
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
