"""nsjax.data: converters to planning samples, the ArrayRecord sample store, grain pipelines.

Schema, sources and layout: nsjax/data/README.md. Entry points:
  nsjax.data.store.open_store(path) -> SampleStore
  nsjax.data.decisions.load_decisions(path) -> DecisionTable (the decisions store)
  nsjax.data.pipeline.make_dataset(store_dir, *, batch_size, seed, ...) -> grain MapDataset of Batch
  nsjax.data.synthetic.generate(out_dir, *, num_scenes, seed, ...)
  nsjax.data.convert.convert_source(source, out_dir, ...), synthetic_store(out_dir, ...)
  nsjax.data.config.get_section()
Submodules are imported on use so that `import nsjax.data` stays light.
"""

from nsjax.data.schema import DataError

__all__ = ["DataError"]
