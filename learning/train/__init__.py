"""The one training loop: config, optimization, EMA, checkpoints, resume, distributed data parallel."""
