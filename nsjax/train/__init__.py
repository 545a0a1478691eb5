"""Training: data-parallel train step (`step`), logs (`logs`), multi-host start-up (`distributed`, `launch`)
and the loop (`loop.train(config, workdir)`; `nsjax train` evaluates after it); the workdir it writes
(inputs, checkpoints, lock) is `nsjax.workdir`'s, the optimiser `nsjax.optim`'s. Submodules are imported
explicitly so that reading the config does not import the model."""
