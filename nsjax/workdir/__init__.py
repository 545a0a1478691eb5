"""What a workdir is, for every command that reads or writes one: its inputs, prepared on first use
(`inputs`), the config they and the run were made with (`config`), its checkpoints and the planner restored
from them (`state`, `checkpoint`), and the lock that keeps one writer on it (`lock`). Training writes a
workdir; evaluation, explanation and simulation read it without importing training."""
