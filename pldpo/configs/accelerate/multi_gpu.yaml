# DDP over all GPUs of one machine (set num_processes to the GPU count):
#   accelerate launch --config_file configs/accelerate/multi_gpu.yaml -m pldpo.cli train --config ...
# The effective batch is per_device_batch_size × gradient_accumulation_steps × num_processes.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 8
gpu_ids: all
machine_rank: 0
main_training_function: main
mixed_precision: 'no'
use_cpu: false
