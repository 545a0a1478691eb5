"""Shared test fixtures."""

from __future__ import annotations

import os
import pathlib
import tempfile

import pytest

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
# Real nuScenes-derived data lives beside the checkout and is never copied in.
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> pathlib.Path:
    if not SHARED_DATA.is_dir():
        # CI always has the data beside its clone: there a missing folder is a failure, never a quiet skip.
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(f"shared data folder {SHARED_DATA} is absent (CI=true: the real-data tests must run)")
        pytest.skip("shared data folder ../shared/data is absent beside the checkout")
    return SHARED_DATA


# The files whose tests take longest, longest first (their setup and calls added up, as
# `pytest --durations=0` reports them): under `make test`'s workers a file runs on one worker, so these
# start first and the short files fill in around them. The other files keep their collection order.
SLOWEST_FIRST = (
    "test_train_multihost",
    "test_benchmarks",
    "test_notebook",
    "test_train",
    "test_faults",
    "test_llm_extractors",
    "test_augment",
    "test_eval",
    "test_report",
    "test_config_reads",
)


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    order = {id(item): n for n, item in enumerate(items)}
    items.sort(key=lambda item: (rank.get(item.path.stem, len(rank)), order[id(item)]))


def pytest_configure(config):
    # Identical programs (the same train step built again for a resumed run, or in
    # a subprocess) compile once per test session: JAX's persistent cache.
    import jax

    cache = os.environ.setdefault(
        "JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "nsjax-test-jax-cache")
    )
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
