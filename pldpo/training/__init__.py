"""Training: config, preference rows -> samples, log-probs, the PL-DPO loss, the model and the loop.

``config`` (typed run config), ``data`` (rows -> tokenised samples), ``packing`` (per-candidate
log-probs), ``loss`` (PL-DPO + NLL), ``metrics`` (ranking metrics), ``model`` (loading, LoRA),
``ref_cache`` (reference log-probs on disk), ``vision`` (the visual prefix), ``tiny_model`` (the
embedded default model), ``inputs`` and ``run_dir`` (checks of paths and output folders),
``trainer`` (the loop).
"""
