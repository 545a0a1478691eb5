"""llama-cpp-python's OpenAI-compatible server, with weight repacking off.

`python -m nsjax.reasoning.extractors.llamacpp_server --model FILE.gguf ...`
takes the arguments of `python -m llama_cpp.server` and runs it after
`llamacpp.disable_weight_repacking()` (the repack kernels of some CPU builds
crash on multi-token batches; see `llamacpp._no_weight_repacking`).
"""

from __future__ import annotations

import runpy

from nsjax.reasoning.extractors.llamacpp import disable_weight_repacking


def main() -> None:
    disable_weight_repacking()
    runpy.run_module("llama_cpp.server", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
