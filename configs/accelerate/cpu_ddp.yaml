# Two CPU processes with DDP over gloo (tests and laptops):
#   accelerate launch --config_file configs/accelerate/cpu_ddp.yaml -m pldpo.cli train --config ...
# The trainer builds Accelerator(cpu=True) when no GPU is visible. Note: `--cpu --num_processes 2` on the
# command line silently runs a single process; this file (MULTI_CPU) or torchrun start two.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_CPU
num_machines: 1
num_processes: 2
machine_rank: 0
main_process_ip: 127.0.0.1
main_process_port: 29517
mixed_precision: 'no'
use_cpu: true
