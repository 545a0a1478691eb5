"""Bicycle model: rollout + gradient of B x M trajectories per call, `lax.scan` vs Python-unrolled.

    .venv/bin/python benchmarks/bench_kbm.py [--batch 32] [--modes 18] [--repeats 200]

Both are jit-compiled `value_and_grad` of the summed positions of an RK2
rollout (T = 6 steps, 2 sub-steps: the planner's default) over random
bounded controls; the unrolled one is a Python loop over `kbm.rk2_step`
that XLA sees as straight-line code. Same outputs asserted.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

HORIZON = 6  # T steps
SUBSTEPS = 2  # model.kbm_substeps default


def _unrolled(state0, controls, *, dt, substeps):
    from nsjax import kbm

    h, state, out = dt / substeps, state0, []
    for k in range(controls.shape[-2]):
        for _ in range(substeps):
            state = kbm.rk2_step(state, controls[..., k, :], h)
        out.append(state)
    import jax.numpy as jnp

    return jnp.stack(out, axis=-2)


def make_fns(*, dt: float = 0.5, substeps: int = SUBSTEPS):
    import jax
    import jax.numpy as jnp

    from nsjax import kbm

    def loss(rollout):
        def f(raw, v0):
            controls = kbm.bound_controls(raw)
            zero = jnp.zeros_like(v0)
            state0 = jnp.stack([zero, zero, v0, zero], -1)
            return jnp.sum(rollout(state0, controls)[..., :2])

        return jax.jit(jax.value_and_grad(f))

    scan = loss(lambda s, c: kbm.rollout(s, c, dt=dt, substeps=substeps))
    unrolled = loss(lambda s, c: _unrolled(s, c, dt=dt, substeps=substeps))
    return scan, unrolled


def run(*, quick: bool = False, tiny: bool = False, batch: int = 32, modes: int = 18) -> list[dict]:
    import jax

    repeats = 20 if tiny else (200 if quick else 1000)
    rng = np.random.default_rng(0)
    raw = jax.numpy.asarray(rng.normal(size=(batch, modes, HORIZON, 2)), jax.numpy.float32)
    v0 = jax.numpy.asarray(rng.uniform(0, 15, (batch, modes)), jax.numpy.float32)
    scan, unrolled = make_fns()
    compile_s = {}
    for name, fn in (("scan", scan), ("unrolled", unrolled)):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(raw, v0))
        compile_s[name] = time.perf_counter() - t0
    (vs, gs), (vu, gu) = scan(raw, v0), unrolled(raw, v0)
    if not (np.allclose(vs, vu, rtol=1e-5) and np.allclose(gs, gu, rtol=1e-4, atol=1e-5)):
        raise AssertionError("scan and unrolled rollouts disagree")
    t_scan = C.times(lambda: jax.block_until_ready(scan(raw, v0)), repeats=repeats, warmup=3)
    t_unr = C.times(lambda: jax.block_until_ready(unrolled(raw, v0)), repeats=repeats, warmup=3)
    us_scan, us_unr = 1e6 * float(np.median(t_scan)), 1e6 * float(np.median(t_unr))
    C.log(f"kbm: scan {us_scan:.1f} us, unrolled {us_unr:.1f} us per call ({batch} x {modes})")
    return [
        C.row("kbm_unrolled_vs_scan", us_unr / us_scan, "x", a="Python-unrolled rollout + grad (us/call)",
              b="lax.scan rollout + grad (us/call)", a_value=us_unr, b_value=us_scan, unit_ab="us/call",
              compile_s_unrolled=compile_s["unrolled"], compile_s_scan=compile_s["scan"],
              p99_us_unrolled=1e6 * float(np.percentile(t_unr, 99)), p99_us_scan=1e6 * float(np.percentile(t_scan, 99)),
              shape=f"{batch} x {modes} x T{HORIZON}, {SUBSTEPS} RK2 sub-steps"),
    ]  # fmt: skip


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--modes", type=int, default=18)
    args = p.parse_args()
    for r in run(quick=args.quick, batch=args.batch, modes=args.modes):
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    C.reexec_with_huge_pages()
    sys.exit(main())
