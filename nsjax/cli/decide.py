"""`nsjax decide SCENE.json [--rules FILE.lp] [--extractor NAME] [--json]`."""

from __future__ import annotations

import json
import pathlib
import sys

from nsjax.errors import UserError

SHOW_REJECTED = 20  # rejected rules printed one per line; past this, one summary line


class RulesFileError(UserError):
    """A --rules file cannot be used; the message names it."""


def add_arguments(parser) -> None:
    parser.add_argument("scene", help="scene JSON file (the scene contract of nsjax.reasoning.scene)")
    parser.add_argument("--rules", help="extra ASP rules file, validated like extracted rules")
    parser.add_argument(
        "--extractor",
        default=None,
        help="rule extractor: template, openai, llamacpp, or none (default: the config's, template)",
    )
    parser.add_argument("--json", action="store_true", help="print {action, speed, tier, trace} as JSON")


def run(args) -> int:
    from nsjax.reasoning import api, extractors, scene as scene_mod

    try:
        scene = scene_mod.load_scene(args.scene)
    except scene_mod.SceneError as e:
        print(f"nsjax decide: malformed scene: {e}", file=sys.stderr)
        return 2
    from nsjax.reasoning.config import get_section

    config = get_section()
    rules = read_rules_file(args.rules, int(config.max_rule_text_chars)) if args.rules else None
    name = args.extractor or str(config.extractor)
    extractor = None if name == "none" else name
    try:
        decision = api.Reasoner(config, extractor).decide(scene, rules, validated=True)
    except extractors.ExtractorError as e:
        print(f"nsjax decide: {e}", file=sys.stderr)
        return 2
    t = decision.trace
    if args.json:
        print(json.dumps(decision.to_json(), indent=1))
    else:
        w = t["winner"]
        print(f"final_decision({decision.action}, {decision.speed})  tier={decision.tier}  by {w['source']}")
        print(f"fired axioms: {', '.join(t['fired_axioms'])}")
        if t["lowered_by"]:
            print(f"speed lowered by: {', '.join(t['lowered_by'])}")
        ex = t["extractor"]
        if ex:
            print(
                f"extractor: {ex['source']} ({ex['rules']} rules)"
                + (f"; fallback: {ex['fallback']}" if ex["fallback"] else "")
            )
        for d in t["demoted_rules"]:
            print(f"demoted ({d['claimed']} -> {d['type']}): {d['rule']}")
        timing = t["timing_ms"]
        print(f"timing ms: encode {timing['encode']:.3f}, ground {timing['ground']:.3f}, solve {timing['solve']:.3f}")
    rejected = t["rejected_rules"]
    for r in rejected[:SHOW_REJECTED]:
        print(f"rejected rule: {r['rule']!r}: {r['reason']}", file=sys.stderr)
    if len(rejected) > SHOW_REJECTED:
        print(f"... and {len(rejected) - SHOW_REJECTED} more rejected rules (all of them: --json)", file=sys.stderr)
    return 0


def read_rules_file(path, max_chars: int) -> str:
    """The text of a rules file, refused (UserError naming the file) when too large or not UTF-8."""
    p = pathlib.Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(max_chars + 1)  # never more than the cap into memory
    except OSError as e:
        raise RulesFileError(f"rules file {p}: cannot read ({e.strerror})") from None
    if len(raw) > max_chars:
        raise RulesFileError(f"rules file {p}: over the cap of {max_chars} bytes (reasoning.max_rule_text_chars)")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise RulesFileError(
            f"rules file {p}: not UTF-8 text (byte {e.start}: {raw[e.start : e.start + 1]!r})"
        ) from None
