# Small dataset for the embedded CPU demo and quick checks (seconds).
#   pldpo generate --config configs/data/tiny.yaml --out runs/tiny-data
town: town01
num_routes: 67
num_samples: 1024
seed: 0
batch_size: 128
workers: 2
