"""nsjax.data: converters to planning samples, the ArrayRecord sample store, grain pipelines.

Schema, sources and layout: nsjax/data/README.md. Entry points:
  nsjax.data.store.open_store(path) -> SampleStore
  nsjax.data.decisions.load_decisions(path) -> DecisionTable (the decisions store)
  nsjax.data.pipeline.make_dataset(store_dir, *, batch_size, seed, ...) -> grain MapDataset of Batch
  nsjax.data.synthetic.generate(out_dir, *, num_scenes, seed, ...)
  nsjax.data.convert.convert_source(source, out_dir, ...), synthetic_store(out_dir, ...)
  nsjax.data.config.get_section()
Bad input raises `nsjax.data.schema.DataError`.

Submodules are imported on use, and this package imports none: a process that
needs only the synthetic simulator (`synthetic`'s spawned workers) then loads
numpy, not jax (~2 s of start-up per worker).
"""
