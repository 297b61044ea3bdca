# PL-DPO + NLL, the paper's full-size settings (DESIGN §3-4): LLaMA-7B-class model, LoRA r=32 α=32 on all
# seven projections, 8-bit AdamW, lr 1e-5, batch 4 × 8 accumulation, 3 epochs, warm-up 3 %, bf16,
# gradient checkpointing, λ = 0.1, β per scene type.
#   accelerate launch --config_file configs/accelerate/multi_gpu.yaml -m pldpo.cli train \
#       --config configs/train/pldpo_nll_llama7b.yaml model.name_or_path=models/llama-7b \
#       data.path=runs/data train.output_dir=runs/pldpo_7b
# model.name_or_path: a local directory holding a LLaMA-7B-class causal LM (config.json, safetensors,
# tokenizer), e.g. one of your own fine-tuned SFT checkpoints, or a hub id when the machine can download.
# The reference policy is this model with the adapter disabled. For 24 GB cards add model.load_in_4bit=true.
stage: pldpo
model:
  name_or_path: models/llama-7b
  tokenizer: null
  dtype: bfloat16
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
  # the dataset card of the same method lists 0.40 for turns; the paper text says 0.35
  beta_by_scene: {turn: 0.35, normal: 0.12, braking: 0.25, speed_adjust: 0.20, junction: 0.18,
                  pedestrian: 0.35, red_light: 0.35}
  nll_weight: 0.1
  nll_reduction: mean
data:
  path: runs/data
  eval_fraction: 0.05
  max_length: 1024
  on_bad_row: error
  max_samples: null
  protect_prompt_tokens: 32
  protect_from: null
  prompt_conditions: []
  prompt_condition_share: {}     # {condition: share of rows} re-rendered under it (default all rows)
train:
  output_dir: runs/pldpo_7b
  lr: 1.0e-5
  per_device_batch_size: 4
  gradient_accumulation_steps: 8
  epochs: 3.0
  max_steps: null
  warmup_ratio: 0.03
  weight_decay: 0.0
  max_grad_norm: 1.0
  optimizer: adamw_8bit
  bf16: true
  gradient_checkpointing: true
  packed: true
  precompute_ref: false
  ref_cache_dir: null
  group_by_length: false        # batch samples of similar length together (less padding)
  seed: 0
  cpu_threads: null
  log_every: 10
  eval_every: 500
  save_every: 500
  save_total_limit: 2
  merge_adapter: false
eval:
  conditions: [template, flat, csn]
  batch_size: 8
  noise: {distance_sigma_m: 0.0, speed_noise_pct: 0.0, miss_rate: 0.0, seed: 0}  # perception noise (none)
  action_check_samples: 0
