"""A checkpoint save on a disk that fills up: one OSError naming the step, no writer-thread tracebacks, no
half-written directory, the finished checkpoints intact. On a real full filesystem (a 1 MiB tmpfs), because
the failure comes from orbax's tensorstore writer threads, which a patched Python write never reaches."""

from __future__ import annotations

import dataclasses
import errno
import shutil
import subprocess

import jax
import jax.numpy as jnp
import pytest

from nsjax.workdir import checkpoint


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class _State:
    """A stand-in for TrainState: what `checkpoint.save` reads (`step`) and some weights. w: (n,) float32."""

    step: jax.Array
    w: jax.Array


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs mounted at tmp_path/small (this machine's tests run as root, as CI's)."""
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1M", "tmpfs", str(mount)], capture_output=True, text=True
    )
    if done.returncode != 0:
        pytest.skip(f"mounting a 1 MiB tmpfs needs root and mount rights: {done.stderr.strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], check=False)


def test_a_full_disk_is_one_error_naming_the_step(small_disk, capfd):
    manager = checkpoint.make_manager(small_disk / "run", keep=3)
    assert checkpoint.save(manager, _State(step=jnp.int32(1), w=jnp.zeros(1000, jnp.float32)), force=True)
    capfd.readouterr()
    with pytest.raises(OSError) as info:  # 4 MB of weights on a 1 MiB disk
        weights = jax.random.normal(jax.random.key(0), (1_000_000,), jnp.float32)  # incompressible
        checkpoint.save(manager, _State(step=jnp.int32(2), w=weights), force=True)
    assert info.value.errno == errno.ENOSPC
    assert info.value.filename == str(small_disk / "run" / "checkpoints" / "2")
    assert "step 2" in info.value.strerror
    _, err = capfd.readouterr()
    assert "Traceback" not in err and "RESOURCE_EXHAUSTED" not in err, err  # the writer threads stayed quiet
    left = sorted(p.name for p in (small_disk / "run" / "checkpoints").iterdir())
    assert left == ["1"], left  # the finished step, and nothing half-written
    assert checkpoint.saved_steps(small_disk / "run") == [1]
    assert shutil.disk_usage(small_disk).free > 500_000  # the failed write's space is given back


def test_other_save_errors_are_not_taken_for_a_full_disk():
    assert checkpoint._out_of_space(OSError(errno.EDQUOT, "Disk quota exceeded"))
    assert checkpoint._out_of_space(ValueError("RESOURCE_EXHAUSTED: Error writing local file: No space left on device"))
    assert not checkpoint._out_of_space(ValueError("shapes (3,) and (4,) differ"))
    assert not checkpoint._out_of_space(OSError(errno.EACCES, "Permission denied"))
