# The pre-flight checklist's thresholds (flightlab checklist; flightlab/settings/checklist.py
# documents every field). A mission names its own file in crazyflie.checklist; this one is
# what applies when it names none.

link:
  window_s: 3.0            # the link and the standing estimate are watched this long, s
  latency_warn_ms: 10.0    # echo round trip p95 (cflib's link statistics)
  latency_fail_ms: 50.0
  telemetry_warn: 0.9      # share of the expected telemetry packets received
  telemetry_fail: 0.5
estimate:
  variance_max_m2: 0.001   # every Kalman position variance after the estimator reset
  still_max_m: 0.02        # the estimate's motion while the vehicle stands
mocap:
  rate_hz: [80.0, 120.0]   # each body's pose rate
  jitter_warn_ms: 5.0      # standard deviation of the pose intervals
  agree_max_m: 0.1         # mocap position against the vehicle's own estimate
battery_margin_v: 0.1      # warn below watchdog.battery_warn_v + this (fail below it)
start_tolerance_m: 0.2     # each vehicle at its mission start (x, y)
arm: true                  # arm and disarm through the supervisor
emergency_stop: false      # send an emergency stop (the vehicle must be rebooted after)
dry_run_episodes: 1        # simulated dry run of the mission, policy and chain
confirmations:
  - propellers are on, undamaged and the right way round
  - the flight area is clear of people and objects
  - someone stands at the kill switch
valid_for_min: 30.0        # flightlab fly needs a passing checklist at most this old
