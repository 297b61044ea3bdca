# Pretraining of the embedded tiny Llama: full-parameter NLL on prompt + chosen action, every
# training row rendered as flat and csn text, a quarter of them also as template text. The
# stand-in for a VLA's own driving training (LMDrive): the model that comes out drives from its
# text, and LoRA PL-DPO then aligns it, as in the paper. Its model/ directory is the next stage's model.name_or_path.
#   pldpo train --config configs/train/pretrain_tiny_cpu.yaml model.name_or_path=runs/tiny \
#       data.path=runs/data train.output_dir=runs/pretrain
# Same keys as the other configs (pldpo/training/config.py); lora is unused by this stage.
stage: pretrain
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
  prompt_conditions: [template, flat, csn]
  # a quarter of the rows as template text: template prompts do not determine the action, and a full share
  # of them slows the learning of flat / csn (README, "The base policy"); enough to keep reading template
  prompt_condition_share: {template: 0.25}
train:
  output_dir: runs/demo/pretrain
  lr: 1.2e-3                    # the best of 4e-3 / 2e-3 / 1.2e-3 / 8e-4 at 1,300 steps (README, "The base policy")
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
  merge_adapter: null
eval:
  conditions: [template, flat, csn]
  batch_size: 16
  noise: {distance_sigma_m: 0.0, speed_noise_pct: 0.0, miss_rate: 0.0, seed: 0}  # perception noise (none)
  action_check_samples: 200
