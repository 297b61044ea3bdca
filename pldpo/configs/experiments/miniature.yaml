# The paper's experiment in miniature (pldpo/pipelines/experiment.py; mirrors ExperimentConfig). Stage times and numbers
# in docs/experiment.md.
#   pldpo experiment --config configs/experiments/miniature.yaml --out runs/experiment
#   pldpo experiment --config configs/experiments/miniature.yaml --out runs/exp-quick --quick
# Every objective is a LoRA run on the same pretrained base, same data, steps and seed.
data:
  num_samples: 2000        # town01 training samples (paper scene mix and K)
  seed: 0
  prompt_condition: mixed  # template / flat / csn per sample
  test_samples: 2400       # test dataset of seed + 1000 (fresh scenes for the generated-action checks)
  pretrain_samples: 12000  # the base policy's driving data, seed + 2000 (pretraining and tokenizer; 0 = the above)
model:                     # the demo's 0.93 M model, digit tokenizer
  vocab_size: 2048
  hidden_size: 128
  num_layers: 4
  num_heads: 4
  intermediate_size: 384
  max_position_embeddings: 2048
  seed: 0
  numbers: digits
pretrain:                  # full-parameter NLL: the base policy shared by all objectives (the demo's recipe)
  max_steps: 2400
  lr: 1.2e-3
  batch_size: 16
  nll_reduction: mean
  stop_repeat: 3           # rows whose expert stops while moving, 3 times per epoch
objectives:
  names: [sft, dpo_pairs, pl, pl_nll, pl_nll_fixed_beta, pl_nll_negatives]   # pl_nll_negatives: + the base policy's own risky actions as rejected
  max_steps: 120
  lr: 1.0e-3
  batch_size: 8
  seed: 0
  nll_weight: 0.1          # λ of the +NLL objectives
  nll_reduction: sum       # their NLL summed over the chosen action's tokens (mean: λ/60 per token, = PL-DPO)
  beta_by_scene: {turn: 0.35, normal: 0.12, braking: 0.25, speed_adjust: 0.20, junction: 0.18,
                  pedestrian: 0.35, red_light: 0.35}
  fixed_beta: null         # β of pl_nll_fixed_beta for every scene type (null = the table's mean)
  negatives_conditions: []  # pl_nll_negatives: only rows with these prompt conditions get one ([] = every row)
  share_reference: true    # one reference log-prob cache (OUT/ref_cache) for every preference objective
offline:
  conditions: [template, flat, csn]
  compare_condition: csn   # text of the objective comparisons
  action_rows: 2400        # test rows generated per policy, condition and noise level (about 75 expert stops)
  min_stop_rows: 60        # refuse a check with fewer rows where the expert stops
  ranking_rows: 100        # held-out training rows for the implicit-reward ranking metrics (per condition)
  batch_size: null         # generation batch (null = the decoder's default)
  bootstrap_resamples: 1000
  bootstrap_seed: 0
noise:                     # [distance σ m, speed ± %, actor miss rate]
  levels: {clean: [0.0, 0.0, 0.0], moderate: [1.0, 10.0, 0.1], extreme: [3.0, 30.0, 0.3]}
  conditions: [csn]
  policies: [base, sft, dpo_pairs, pl_nll]   # pl and pl_nll_fixed_beta matched pl_nll under noise before
  seed: 0
closed_loop:               # the ten configurations: PL-DPO-NLL adapter (pldpo*) vs the base policy (base*)
  configurations: [base, base+csn, base+flat, base+semantic, pldpo, pldpo+ttc, pldpo+semantic, pldpo+csn,
                   pldpo+csn+semantic, pldpo+flat]
  references: true         # expert and do-nothing agents
  routes: []               # all 16 routes of paper16 (the paper's protocol)
  route_length_m: 100.0
  repetitions: 5           # 16 x 5 = 80 paired runs per configuration, as the paper
  stability_seed_offset: 500   # a second run on route seeds + 500 (disjoint); 0 = none
  plot_routes: [base+csn, pldpo+csn]   # their runs in plot_towns drawn under closed_loop/routes/
  plot_towns: [town05]
  policy_period_s: 0.5
  noise_level: moderate    # noise level of the csn+noise condition
  enabled: true
vision:                    # the vision policy: LoRA SFT + a fresh BEV encoder from the base (max_steps 0 = none)
  max_steps: 100
  lr: 3.0e-3
  batch_size: 8
  tokens: 4                # visual prefix tokens L
  vision_only_share: 0.5   # training rows given the fixed vision_only prompt (no scene text)
  conditions: [csn, vision_only]   # checked with the prefix: csn text, and the prefix alone
threads: null              # torch CPU threads of every stage (null = all cores; 1 on a machine shared with other jobs)
