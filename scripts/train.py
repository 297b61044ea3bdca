"""Thin entry point for launchers that want a script path (accelerate launch, torchrun).

    accelerate launch --config_file configs/accelerate/multi_gpu.yaml scripts/train.py \
        --config configs/train/pldpo_nll_llama7b.yaml model.name_or_path=models/llama-7b data.path=runs/data
    torchrun --nproc_per_node 2 scripts/train.py --config configs/train/tiny_cpu.yaml ...

Same arguments as ``pldpo train``.
"""

import sys

from pldpo.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", *sys.argv[1:]]))
