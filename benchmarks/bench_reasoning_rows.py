"""The reasoning rows of `make bench`, from the reasoning helpers' own benchmarks.

Calls `bench_reasoning.bench_latency` (facts + ground + solve per frame on
random 20-60-object scenes, three rule regimes), `bench_reasoning.bench_precompute`
(template extractor over the real nuScenes-mini store, frames/s) and
`bench_llm.run_mode` (the small local LLM, SmolLM2-135M through
llama-cpp-python with a grammar, per frame) when llama-cpp-python and the
model wheel are installed.
"""

from __future__ import annotations

import io
import pathlib
import sys
from contextlib import redirect_stdout

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import _common as C  # noqa: E402

PAPER_REASONING_MS = 5.0  # ms per frame, the paper's symbolic reasoning latency


def run(*, quick: bool = False, tiny: bool = False, llm: bool | None = None) -> list[dict]:
    import bench_reasoning as br

    frames = 20 if tiny else (300 if quick else 1000)
    with redirect_stdout(io.StringIO()):  # their progress lines; the rows carry the numbers
        lat = br.bench_latency(frames, 0)
        pre = br.bench_precompute(40 if tiny else (300 if quick else 1000), None, 1)
    rows = []
    for mode, what in (("fixed_rules", "fixed extracted rules (dual-rate steady state)"),
                       ("template_every_frame", "template rules extracted every frame, extraction + validation included")):  # fmt: skip
        w = lat[mode]["wall_ms"]
        rows.append(C.row(f"reasoning_{mode}_vs_paper_5ms", PAPER_REASONING_MS / w["p50"], "x",
                          a="paper's 5 ms per frame", b=f"facts + ground + solve p50 (ms), {what}",
                          p50_ms=w["p50"], p99_ms=w["p99"], paper_over_p99=PAPER_REASONING_MS / w["p99"],
                          cpu_p50_ms=lat[mode]["cpu_ms"]["p50"], frames=frames))  # fmt: skip
    fgs = lat["template_every_frame"]["facts_ground_solve_wall_ms"]
    rows.append(C.row("reasoning_template_rules_solve_vs_paper_5ms", PAPER_REASONING_MS / fgs["p50"], "x",
                      a="paper's 5 ms per frame", b="facts + ground + solve p50 (ms), template rules of every frame "
                      "(their extraction + validation left out)", p50_ms=fgs["p50"], p99_ms=fgs["p99"],
                      paper_over_p99=PAPER_REASONING_MS / fgs["p99"], frames=frames))  # fmt: skip
    rows.append(C.row("precompute_template_vs_2hz", pre["frames_per_s"] / 2.0, "x",
                      a="template precompute frames/s (real nuScenes-mini, traces on)", b="2 frames/s (nuScenes keyframe rate)",
                      a_value=pre["frames_per_s"], b_value=2.0, unit_ab="frames/s", frames=pre["frames"]))  # fmt: skip
    rows += _llm_rows(quick=quick, tiny=tiny, llm=llm, template_fps=pre["frames_per_s"])
    return rows


def _llm_rows(*, quick, tiny, llm, template_fps) -> list[dict]:
    if llm is False or (llm is None and (tiny or quick)):
        C.log("reasoning: LLM row skipped (quick/tiny mode; run the full bench for it)")
        return []
    try:
        import bench_llm

        from nsjax.reasoning.extractors import llamacpp

        llamacpp.smollm2_model_path()
    except Exception as e:  # llama-cpp-python or the model wheel is missing: say so in the table
        C.log(f"reasoning: LLM row skipped ({type(e).__name__}: {e})")
        return [C.row("precompute_llm_s_per_frame", float("nan"), "s", a="SmolLM2-135M rule extraction per frame",
                      b="template extractor per frame", skipped=f"{type(e).__name__}: {e}")]  # fmt: skip
    with redirect_stdout(io.StringIO()):
        frames = bench_llm.real_frames(3)
        ex = llamacpp.LlamaCppExtractor(constraint="grammar", max_tokens=128, n_threads=2)
        res = bench_llm.run_mode(ex, frames)
    per_frame = res["warm_median_ms"] / 1e3
    C.log(f"reasoning: LLM {per_frame:.1f} s per frame")
    return [C.row("precompute_llm_s_per_frame", per_frame, "s", a="SmolLM2-135M (llama-cpp-python, grammar) s per frame, warm median",
                  b="template extractor precompute s per frame", b_value=1.0 / template_fps, a_value=per_frame,
                  llm_over_template=per_frame * template_fps, first_frame_s=res["first_frame_ms"] / 1e3,
                  answers_with_rules=res["answers_with_rules"], frames=res["frames"])]  # fmt: skip
