# DeepSpeed ZeRO-3 (parameters sharded too) on all GPUs of one machine:
#   accelerate launch --config_file configs/accelerate/deepspeed_zero3.yaml -m pldpo.cli train --config ...
# Keep gradient_accumulation_steps equal to train.gradient_accumulation_steps and gradient_clipping to
# train.max_grad_norm. The reference pass runs on the same sharded model with the adapter disabled.
# Needs `pip install deepspeed`.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 3
  gradient_accumulation_steps: 8
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
  zero3_save_16bit_model: true
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: bf16
use_cpu: false
