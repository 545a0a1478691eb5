"""Closed-loop simulation (`nsjax sim`, docs/closed_loop.md): the ego replans every 0.5 s from where it is.

Layers: `world` (a store's scenes in global coordinates, the drivable area),
`sample` (the one place a simulated sample is cut), `dynamics` (the jitted,
vmapped tracker + bicycle model), `policies`, `reactive` (IDM agents),
`loop` (the closed loop and its per-scene state), `metrics` (NAVSIM's PDM score), `results` (a run's
`SimReport`), `animate` (GIFs);
its command line is `nsjax.cli.sim`.
"""
