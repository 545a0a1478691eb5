"""Shared pieces of the benchmark suite: result rows, timing, the machine, prepared inputs.

Every figure is a `row`: a name, a value with its unit, and the two things
compared (measured side by side in the same run), plus details. Prepared
inputs (a small synthetic store with template decisions, the real 6,019-frame
ego-only val store with its decisions) are cached under runs/bench/ so a
rerun does no conversion twice.
"""

from __future__ import annotations

import os
import pathlib
import platform
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from nsjax.runtime import host_memory  # noqa: E402

# Every benchmark script re-executes itself once with huge pages for glibc's large blocks, as `nsjax` does
# (nsjax/runtime/host_memory.py); both frameworks share the process, so both get them.
reexec_with_huge_pages = host_memory.reexec_with_huge_pages

SHARED = REPO.parent / "shared" / "data"
WORK = REPO / "runs" / "bench"  # git-ignored cache of prepared inputs
EGO_VAL_JSON = SHARED / "nuscenes-ego-trajectories" / "ego_trajectories_val.json"
SYNTH_SCENES = 4  # synthetic scenes of the train/inference benchmarks (164 keyframes)
SYNTH_SECONDS = 20.0  # s per synthetic scene
FORCE_2_DEVICES = "--xla_force_host_platform_device_count=2"  # run.py sets it before jax starts


def force_two_devices() -> None:
    """Adds FORCE_2_DEVICES to XLA_FLAGS for this process (before jax is imported: it reads them once)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FORCE_2_DEVICES}".strip()


def plain_env(environ=None) -> dict:
    """`environ` (default os.environ) without the forced device count: for children that stand for what users run
    (`nsjax train`)."""
    env = dict(os.environ if environ is None else environ)
    flags = " ".join(
        f for f in env.get("XLA_FLAGS", "").split() if not f.startswith("--xla_force_host_platform_device_count")
    )
    if flags:
        env["XLA_FLAGS"] = flags
    else:
        env.pop("XLA_FLAGS", None)
    return env


def row(name: str, value: float, unit: str, *, a: str, b: str, **detail) -> dict:
    """One named figure: `value` (unit) compares `a` against `b` (a / b for ratios)."""
    return {"name": name, "value": float(value), "unit": unit, "a": a, "b": b, **detail}


def machine() -> dict:
    import jax

    info = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "jax_backend": jax.default_backend(), "system": platform.platform()}  # fmt: skip
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        info["memory_gib"] = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
        info["load_average_1m"] = round(os.getloadavg()[0], 2)
    except (OSError, ValueError, AttributeError):
        pass
    try:
        import torch

        info["torch"] = torch.__version__
    except ImportError:
        pass
    return info


def machine_label(m: dict) -> str:
    return (
        f"{m.get('cpu', '?')}, {m.get('cores', '?')} cores, {m.get('memory_gib', '?')} GiB, {m.get('jax_backend', '?')}"
    )


def times(fn, *, repeats: int, warmup: int = 1) -> np.ndarray:
    """Wall seconds of `repeats` calls of fn() after `warmup` untimed calls; fn must block until done."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeats)
    for i in range(repeats):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out


def pct_ms(seconds) -> dict:
    a = np.asarray(seconds) * 1e3
    return {"p50_ms": round(float(np.median(a)), 4), "p99_ms": round(float(np.percentile(a, 99)), 4),
            "mean_ms": round(float(a.mean()), 4), "n": int(a.size)}  # fmt: skip


_T0 = time.perf_counter()


def log(msg: str) -> None:
    """A progress line on stderr, stamped with the seconds since the benchmarks started."""
    print(f"[bench {time.perf_counter() - _T0:6.1f} s] {msg}", file=sys.stderr, flush=True)


def bench_config(*, tiny: bool = False):
    """The default config (what `make train` runs); `tiny` shrinks the model for the rot test."""
    from nsjax import configs

    c = configs.cpu_budget()  # experiments/default.py, what `make train` runs
    c.train.allow_pooled_anchors = True  # a few synthetic scenes need not hold 6 futures of every command
    if tiny:
        c.model.d_model, c.model.num_heads, c.model.decoder_layers, c.model.mlp_ratio = 32, 2, 1, 2
        c.data.max_agents, c.data.max_polylines = 16, 16
    return c


def synthetic_inputs(work: pathlib.Path = WORK, *, scenes: int = SYNTH_SCENES, seconds: float = SYNTH_SECONDS,
                     config=None) -> tuple[pathlib.Path, pathlib.Path]:  # fmt: skip
    """(store dir, decisions dir) of a small synthetic set with template decisions; cached under `work`."""
    from nsjax.data import convert, store as store_lib
    from nsjax.data import decisions as dstore
    from nsjax.reasoning import precompute

    config = config if config is not None else bench_config()
    root = pathlib.Path(work) / f"synth-{scenes}x{seconds:g}s-a{config.data.max_agents}-p{config.data.max_polylines}"
    store = convert.synthetic_store(
        root, num_scenes=scenes, seed=0, seconds=seconds, config=config.data, progress=False
    )
    decisions = root / "decisions"
    if not dstore.decided_on(decisions, store_lib.open_store(store)):  # absent, or of a store written since
        precompute.precompute(store, decisions, config=config.reasoning, progress=False, overwrite=True)
    return store, decisions


def ego_val_inputs(work: pathlib.Path = WORK) -> tuple[pathlib.Path, pathlib.Path]:
    """(store, decisions) of the real nuScenes val ego keyframes (6,019, no agents or map); cached."""
    from nsjax.data import config as data_config, convert, store as store_lib
    from nsjax.data import decisions as dstore
    from nsjax.reasoning import precompute

    if not EGO_VAL_JSON.is_file():
        raise FileNotFoundError(f"{EGO_VAL_JSON} is absent: the 6,019-frame benchmarks need ../shared/data")
    store, decisions = pathlib.Path(work) / "ego-val" / "store", pathlib.Path(work) / "ego-val" / "decisions"
    try:
        store_lib.open_store(store)
    except Exception:  # absent or incomplete: (re)convert
        cfg = data_config.get_section()
        cfg.split = "val"
        convert.convert_source(
            "ego-trajectories", store, config=cfg, input_path=EGO_VAL_JSON, progress=False, overwrite=True
        )
    if not dstore.decided_on(decisions, store_lib.open_store(store)):  # absent, or of a store written since
        precompute.precompute(store, decisions, progress=False, overwrite=True)
    return store, decisions


def ego_subset_inputs(work: pathlib.Path = WORK, *, lean: bool, scenes: int = 24) -> tuple[pathlib.Path, pathlib.Path]:
    """(store, decisions) of the first `scenes` nuScenes val ego scenes; cached.

    lean: the store's shapes follow the data (no agents, GT boxes or map: sizes 0, `convert.shapes_for`);
    otherwise the default padded shapes (64 agents, 128 GT boxes, 96 x 20 polyline points, all invalid).
    """
    from nsjax.data import config as data_config, convert, ego_trajectories, store as store_lib
    from nsjax.data.scene import Shapes
    from nsjax.data import decisions as dstore
    from nsjax.reasoning import precompute

    if not EGO_VAL_JSON.is_file():
        raise FileNotFoundError(f"{EGO_VAL_JSON} is absent: the ego benchmarks need ../shared/data")
    root = pathlib.Path(work) / f"ego-val-{scenes}-{'lean' if lean else 'padded'}"
    store, decisions = root / "store", root / "decisions"
    cfg = data_config.get_section()
    desc = {"name": "ego-trajectories", "input": EGO_VAL_JSON.name, "split": "val", "ego_only": True, "scenes": scenes}
    shapes = convert.shapes_for(desc, cfg) if lean else Shapes.from_config(cfg)
    try:
        store_lib.open_store(store)
    except Exception:  # absent, incomplete or of an older schema: (re)convert
        units = ego_trajectories.iter_scenes(EGO_VAL_JSON)[:scenes]
        store_lib.convert(store, units, shapes=shapes, source=desc, scenes_per_shard=cfg.scenes_per_shard, overwrite=True,
                          progress=False)  # fmt: skip
    if not dstore.decided_on(decisions, store_lib.open_store(store)):  # absent, or of a store written since
        precompute.precompute(store, decisions, progress=False, overwrite=True)
    return store, decisions


def section_main(run, doc: str) -> int:
    """A section module run as a script: its rows as JSON lines (`--quick` for the routine sizes)."""
    reexec_with_huge_pages()
    import argparse
    import json

    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    args = p.parse_args()
    for r in run(quick=args.quick):
        print(json.dumps(r))
    return 0
