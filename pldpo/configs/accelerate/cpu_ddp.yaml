# Two CPU processes with DDP over gloo (tests, laptops):
#   accelerate launch --config_file configs/accelerate/cpu_ddp.yaml -m pldpo.cli train --config ...
# accelerate's launcher starts the processes only through its multi-GPU path (torch.distributed.run);
# the trainer then builds Accelerator(cpu=True) when no GPU is visible, which joins them with gloo.
# (distributed_type MULTI_CPU or `--cpu --num_processes 2` silently run a single process.)
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 2
machine_rank: 0
main_process_port: 29517
mixed_precision: 'no'
use_cpu: false
