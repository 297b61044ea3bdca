# FSDP (full sharding, one wrap unit per decoder layer) on all GPUs of one machine:
#   accelerate launch --config_file configs/accelerate/fsdp.yaml -m pldpo.cli train --config ...
# use_orig_params keeps frozen base weights and trainable LoRA weights in the same wrap units.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
fsdp_config:
  fsdp_version: 1
  fsdp_sharding_strategy: FULL_SHARD
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_transformer_layer_cls_to_wrap: LlamaDecoderLayer
  fsdp_backward_prefetch: BACKWARD_PRE
  fsdp_state_dict_type: SHARDED_STATE_DICT
  fsdp_use_orig_params: true
  fsdp_cpu_ram_efficient_loading: true
  fsdp_sync_module_states: true
  fsdp_offload_params: false
num_machines: 1
num_processes: 8
machine_rank: 0
mixed_precision: bf16
use_cpu: false
