# SFT (NLL on the chosen action) of the embedded tiny Llama, CPU, a few minutes: gives the PL-DPO
# stage a meaningful reference policy; its merged/ model is the next stage's model.name_or_path.
#   pldpo train --config configs/train/sft_tiny_cpu.yaml model.name_or_path=runs/tiny \
#       data.path=runs/data train.output_dir=runs/sft
# Same keys as the full-size configs (pldpo/training/config.py); only the sizes and the lr are scaled down.
stage: sft
model:
  name_or_path: runs/demo/tiny_model   # `pldpo build-tiny-model` output, or an SFT run's merged/ directory
  tokenizer: null
  dtype: float32
  attn_implementation: sdpa
  load_in_4bit: false
  use_chat_template: false
  trust_remote_code: false
  vision: none                  # none | bev (BEV raster of the scene, pldpo.vision) | features (visual_features column)
  vision_tokens: 16             # bev: prefix tokens L (a square)
  vision_feature_dim: null      # features: token width F (null = the LM's hidden size)
  vision_projector: true        # features: trainable linear F -> hidden projector
lora:
  r: 32
  alpha: 32
  dropout: 0.05
  target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]
loss:
  type: pl
  beta_by_scene: {turn: 0.35, normal: 0.12, braking: 0.25, speed_adjust: 0.20, junction: 0.18,
                  pedestrian: 0.35, red_light: 0.35}
  nll_weight: 0.1
  nll_reduction: mean
data:
  path: runs/demo/data
  eval_fraction: 0.1
  max_length: 512
  on_bad_row: error
  max_samples: null
  protect_prompt_tokens: 32
  protect_from: null
  prompt_conditions: []
  prompt_condition_share: {}     # {condition: share of rows} re-rendered under it (default all rows)
train:
  output_dir: runs/demo/sft
  lr: 3.0e-3
  per_device_batch_size: 8
  gradient_accumulation_steps: 1
  epochs: 3.0
  max_steps: 300
  warmup_ratio: 0.03
  weight_decay: 0.0
  max_grad_norm: 1.0
  optimizer: adamw_8bit
  bf16: false
  gradient_checkpointing: false
  packed: true
  precompute_ref: false
  ref_cache_dir: null
  group_by_length: false        # batch samples of similar length together (less padding)
  seed: 0
  cpu_threads: 1
  log_every: 10
  eval_every: 100
  save_every: 100
  save_total_limit: 2
  merge_adapter: true
eval:
  conditions: [template, flat, csn]
  batch_size: 16
  noise: {distance_sigma_m: 0.0, speed_noise_pct: 0.0, miss_rate: 0.0, seed: 0}  # perception noise (none)
  action_check_samples: 100
