# One GPU, no distribution:
#   accelerate launch --config_file configs/accelerate/single_gpu.yaml -m pldpo.cli train --config ...
# bf16 autocast is switched by train.bf16 in the training config, not here.
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
num_machines: 1
num_processes: 1
gpu_ids: '0'
mixed_precision: 'no'
use_cpu: false
