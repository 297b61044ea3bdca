# On-policy iteration (pldpo/pipelines/on_policy.py; mirrors OnPolicyConfig). Results in docs/on_policy.md.
#   pldpo iterate --config configs/experiments/on_policy.yaml --out runs/on-policy
#   pldpo iterate --config configs/experiments/on_policy.yaml --out runs/iterate-quick --quick
# data / model / pretrain / objectives are the experiment's (configs/experiments/miniature.yaml) with its defaults:
# the base policy, SFT and off-policy PL-DPO-NLL are the experiment's stages with its keys.
data:
  num_samples: 2000        # generated (expert-state) town01 rows: SFT and off-policy PL-DPO-NLL train on them
  seed: 0
  prompt_condition: mixed
  test_samples: 2400       # fresh test rows of seed + 1000 (the offline check)
  pretrain_samples: 12000  # the base policy's driving data (seed + 2000)
objectives:                # the off-policy objectives; every round's PL-DPO-NLL uses the same settings
  names: [sft, pl_nll]
  max_steps: 120
  lr: 1.0e-3
  batch_size: 8
  seed: 0
  nll_weight: 0.1
  nll_reduction: sum
rounds:
  count: 3                 # collect → PL-DPO-NLL, repeated
  samples: 512             # on-policy rows per round
  seed: 0                  # round k collects with seed + k
  batch_size: 256          # rows per collection batch (each of collect.runs routes gives ~ batch_size / runs points)
  reference: previous      # previous: train on (and against) round k-1's merged policy; base: always the base
  data: round              # round | accumulated | with_expert (+ the generated rows)
collect:                   # the settings of pldpo collect (collect.iteration is set per round)
  policy_samples: 4
  temperature: 1.0
  chosen: expert           # expert | lowest_risk
  branch_every_s: 2.0
  route_length_m: 300.0
  runs: 32
  drive_condition: csn
offline:
  conditions: [csn]
  compare_condition: csn
  action_rows: 2400
  min_stop_rows: 60
  ranking_rows: 0
closed_loop:
  conditions: [csn]        # every policy drives under each
  routes: []               # all 16 routes of paper16 (the paper's protocol)
  route_length_m: 100.0
  repetitions: 5           # 80 paired runs per configuration
  stability_seed_offset: 500
  policy_period_s: 0.5
threads: null
