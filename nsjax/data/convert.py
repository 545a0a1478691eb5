"""Source -> store conversion, shared by the CLI and `make train`."""

from __future__ import annotations

import dataclasses
import json
import pathlib

from nsjax.data import config as data_config, ego_trajectories, nuscenes_source, scenarionet, store, synthetic
from nsjax.data import perception as perception_
from nsjax.data.scene import Shapes
from nsjax.data.schema import DataError

SOURCES = ("nuscenes", "scenarionet", "ego-trajectories", "synthetic")


def scenes_for(source: str, config, input_path=None) -> tuple[list, dict]:
    """(scene (key, loader) list, manifest description) of a source under `config` (data section)."""
    V, L = config.points_per_polyline, config.map_chunk_length
    if source in ("nuscenes", "synthetic"):
        if not (input_path or config.dataroot):
            raise DataError(f"{source} source needs --dataroot (or config data.dataroot)")
        root = pathlib.Path(input_path or config.dataroot)
        version = config.version if source == "nuscenes" else synthetic.VERSION
        scenes = nuscenes_source.iter_scenes(root, version, config.split, points_per_polyline=V, chunk_length=L,
                                             use_map=config.use_map, use_can_bus=config.use_can_bus)  # fmt: skip
        desc = {"name": source, "dataroot": root.name, "version": version, "split": config.split,
                "map": config.use_map and (root / "maps" / "expansion").is_dir(),
                "can_bus": config.use_can_bus and (root / "can_bus").is_dir()}  # fmt: skip
        marker = root / version / synthetic.GENERATOR_FILE
        if marker.is_file():  # a synthetic dataset: its parameters identify the conversion
            desc["generator"] = json.loads(marker.read_text())
    elif source == "scenarionet":
        if input_path is None:
            raise DataError("scenarionet source needs --input (a .pkl file or a folder of them)")
        scenes = list(
            scenarionet.iter_scenes(input_path, points_per_polyline=V, chunk_length=L, use_map=config.use_map)
        )
        if config.split != "all":
            from nuscenes.utils.splits import create_splits_scenes

            splits = create_splits_scenes(verbose=False)
            if config.split not in splits:
                raise DataError(f"unknown split {config.split!r}; known: {sorted(splits)}")
            wanted = set(splits[config.split])
            scenes = [(k, f) for k, f in scenes if k.rsplit("_", 1)[-1] in wanted]
        desc = {"name": source, "input": pathlib.Path(input_path).name, "split": config.split, "keyframe_every": 5}
    elif source == "ego-trajectories":
        if input_path is None:
            raise DataError("ego-trajectories source needs --input (the JSON file or its folder)")
        split = config.split if config.split != "all" else "val"
        path = ego_trajectories.default_file(input_path, split)
        scenes = ego_trajectories.iter_scenes(path)
        desc = {"name": source, "input": path.name, "split": split, "ego_only": True}
    else:
        raise DataError(f"unknown source {source!r}; expected one of {SOURCES}")
    return scenes, desc


def shapes_for(desc: dict, config) -> Shapes:
    """Store shapes that follow the data: an ego-only source has no agents, GT boxes or map, so those sizes are 0.

    The encoder then skips those inputs instead of encoding padding (`nsjax.model.VectorEncoder`).
    """
    shapes = Shapes.from_config(config)
    if desc.get("ego_only"):
        shapes = dataclasses.replace(shapes, max_agents=0, max_gt_boxes=0, max_polylines=0)
    return shapes


def convert_source(source: str, out_dir, *, config=None, input_path=None, shard=(0, 1), overwrite=False, progress=True,
                   perception=None, score_threshold: float = 0.0):  # fmt: skip
    """Converts one source into a store at `out_dir`; returns the manifest (None while shards remain).

    `perception`: a nuScenes detection / tracking results file whose boxes
    become the agents (`nsjax.data.perception`, docs/perception.md).
    """
    config = config if config is not None else data_config.get_section()
    results = perception_.load_results(perception) if perception is not None else None  # before reading any scene
    scenes, desc = scenes_for(source, config, input_path)
    shapes = shapes_for(desc, config)
    hook = None
    if results is not None:
        if desc.get("ego_only"):
            raise perception_.PerceptionError(f"--perception {results.path}: the {source} source is ego-only (no agent slots); "
                                              "use a source with agents (nuscenes, scenarionet, synthetic)")  # fmt: skip
        desc["perception"] = results.describe(score_threshold)
        hook = perception_.PerceptionAgents(results, shapes, score_threshold)
    manifest = store.convert(out_dir, scenes, shapes=shapes, source=desc, scenes_per_shard=config.scenes_per_shard,
                             shard=shard, overwrite=overwrite, progress=progress, records_hook=hook)  # fmt: skip
    if manifest is not None and results is not None:
        extra = perception_.unmatched_tokens(results, store.open_store(out_dir).tokens)
        if extra:
            print(f"note: {len(extra)} of {len(results.boxes)} sample tokens of {results.path} match no converted sample "
                  f"(other scenes or splits?), e.g. {extra[0]!r}")  # fmt: skip
    return manifest


def synthetic_params(config, *, suite: str = "default", num_scenes: int | None = None, seed: int | None = None,
                     seconds: float | None = None) -> dict:  # fmt: skip
    """`synthetic.generate` parameters of a suite (`synthetic.SUITES`): the given values, else the data config's
    (`config`, the data section), a suite's own scene length (`synthetic.SUITE_SECONDS`) before the config's."""
    return dict(
        num_scenes=num_scenes if num_scenes is not None else config.synthetic_scenes,
        seed=seed if seed is not None else config.synthetic_seed,
        seconds=seconds if seconds is not None else synthetic.SUITE_SECONDS.get(suite, config.synthetic_seconds),
        families=synthetic.SUITES[suite],
    )


def synthetic_store(out_dir, *, num_scenes: int | None = None, seed: int | None = None, seconds: float | None = None,
                    config=None, progress: bool = True, suite: str = "default") -> pathlib.Path:  # fmt: skip
    """Synthetic scenes -> nuScenes-format dataset (out_dir/nuscenes) -> store (out_dir/store); returns the store dir.

    `suite`: the family schedule (`synthetic.SUITES`). Both steps are skipped
    when already complete with the same parameters, so `make train` can call
    this every time.
    """
    config = config if config is not None else data_config.get_section()
    params = synthetic_params(config, suite=suite, num_scenes=num_scenes, seed=seed, seconds=seconds)
    out = pathlib.Path(out_dir)
    raw = out / "nuscenes"
    if not synthetic.is_complete(raw, **params, val_every=5):
        synthetic.generate(raw, progress=progress, **params)
    convert_source("synthetic", out / "store", config=config, input_path=raw, progress=progress, overwrite=True)
    return out / "store"
