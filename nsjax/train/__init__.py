"""Training: optimiser (`optim`), data-parallel train step (`step`), checkpoints
(`checkpoint`), logs (`logs`), input preparation (`inputs`) and the loop
(`loop.train(config, workdir)`; `nsjax train` evaluates after it). Submodules are imported
explicitly so that reading the config does not import the model."""
