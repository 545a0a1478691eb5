"""Host tuning in one place, behind the config section `runtime`.

`config`: the knobs, their "auto" / "on" / "off" settings and how a setting
resolves on a backend (no jax: importable before jax starts).
`tuning`: `decide(config.runtime) -> Tuning`, what each knob means in the
terms the core takes (compile options, read options, a niceness).
`host_memory`: glibc's large blocks on huge pages, set when a process starts.

The submodules are imported by name (`from nsjax.runtime import tuning`), so
the CLI can re-execute itself on huge pages before jax is imported.
"""
