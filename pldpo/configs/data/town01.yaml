# Paper-size preference dataset (DESIGN §3): 51,124 samples from town01 over 67 routes.
#   pldpo generate --config configs/data/town01.yaml --out runs/data
town: town01
num_routes: 67
num_samples: 51124
seed: 0
batch_size: 1024
workers: 2
action_format: waypoints
prompt_condition: csn
scene_mix: {turn: 0.402, normal: 0.278, braking: 0.147, speed_adjust: 0.060, junction: 0.056, pedestrian: 0.031,
            red_light: 0.027}
rejected_k: {turn: 3, normal: 2, braking: 3, speed_adjust: 2, junction: 2, pedestrian: 3, red_light: 3}
beta_by_scene: {turn: 0.35, normal: 0.12, braking: 0.25, speed_adjust: 0.20, junction: 0.18, pedestrian: 0.35,
                red_light: 0.35}
max_scene_redraws: 30
sim:
  horizon_s: 4.0
  horizon_by_scene: {red_light: 8.0}  # [s] long enough to reach the stop line
candidates:
  draws_per_round: 7
  max_rounds: 3
  min_risk_margin: 0.05
risk:
  collision_pedestrian: 10.0
  collision_bicycle: 9.0
  collision_vehicle: 8.0
  collision_static: 6.5
  collision_speed: 0.3
  red_light: 5.0
  stop_sign: 4.0  # entering at a stop sign without standing at its line (0/1)
  speed_excess: 1.0  # per m/s above the limit, averaged over the rollout
  min_ttc: 3.0
  ttc_threshold: 3.0
  off_road: 1.5
  route_deviation: 1.0
  progress: 0.08
  comfort: 0.2
  comfort_accel: 3.0
