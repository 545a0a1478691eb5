"""Screenshots of the report pages for the docs: docs/figures/report_sim.png and report_eval.png.

    python experiments/report_screenshots.py [--sim runs/sim/planner/index.html] [--eval runs/default/eval/index.html]

Each page is rendered by headless Chromium from the file system, as tests/test_report.py checks it (the
browser and its driver come with `make setup`); the top of the page, what a reader sees first, is saved.
The pages themselves come from the commands that write them: `make train` (or `make eval`) for the
evaluation, `make sim POLICY=planner` (after `make sim` for the log-replay reference beside it) for the
closed loop.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # tests.browser: the same browser set-up as the tests

from tests import browser  # noqa: E402

PAGES = {
    "sim": (REPO / "runs/sim/planner/index.html", "make sim POLICY=planner"),
    "eval": (REPO / "runs/default/eval/index.html", "make eval"),
}
HEIGHT = {"sim": 1300, "eval": 1900}  # px kept of each page's top: the tables and a first scene / the first frames


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name, (path, _) in PAGES.items():
        parser.add_argument(f"--{name}", type=pathlib.Path, default=path, help=f"the {name} page (default {path})")
    parser.add_argument("--out", type=pathlib.Path, default=REPO / "docs" / "figures", help="folder of the PNGs")
    parser.add_argument("--height", type=int, help="pixels of each page's top to keep (default: sim 1300, eval 1900)")
    args = parser.parse_args(argv)
    missing = [
        f"{getattr(args, n)} (made by `{how}`)" for n, (_, how) in PAGES.items() if not getattr(args, n).is_file()
    ]
    if missing:
        print(f"report_screenshots: missing {'; '.join(missing)}", file=sys.stderr)
        return 2
    with browser.chromium() as driver:
        for name in PAGES:
            page = getattr(args, name)
            state = browser.load(driver, page)
            bad = browser.errors(state) + [i["src"] for i in state["images"] if not i["width"]]
            if bad:
                print(f"report_screenshots: {page} does not render cleanly: {bad}", file=sys.stderr)
                return 1
            out = args.out / f"report_{name}.png"
            browser.screenshot(driver, page, out, max_height=args.height or HEIGHT[name])
            print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
