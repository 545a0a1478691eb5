"""Clingo arbitration: the static base grounded once, per-frame facts switched.

Design (DESIGN.md, "Measured on these machines"): parsing and grounding, not
solving, dominate a fresh Clingo run per frame (~2-5 ms). So one `Control`
holds the base (`axioms/*.lp`) grounded once over `#external` declarations of
every input atom the encoder can emit (finite integer domains); a frame only
flips the truth of its input atoms (`assign_external` on program literals)
and solves (~0.1 ms). Each distinct set of extracted rules is compiled into
its own program part `k` together with a copy of the arbitration
(`arbitrate(k)`), grounded once, and selected by the external `on(k)`; rules
change at the extractor's rate, not per frame (the paper's dual-rate idea).
After `rebuild_parts` rule sets the Control is rebuilt, which bounds memory.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import time

import clingo

from nsjax import vocab
from nsjax.reasoning import facts as facts_mod

AXIOM_FILES = ("vocabulary.lp", "safety.lp")
ARBITRATION_FILE = "arbitration.lp"


class EngineError(RuntimeError):
    """The engine itself failed (never raised for bad rules: those are quarantined)."""


def read_axiom(name: str) -> str:
    return importlib.resources.files("nsjax.reasoning").joinpath("axioms", name).read_text()


def constants(config) -> dict[str, int]:
    """#const values of the axioms (named k_<key> there), at the facts' resolution (m, deciseconds)."""
    ds = lambda s: int(round(float(s) * 10))  # s -> ds
    m = lambda x: int(round(float(x)))
    return {
        "ttc_emergency": ds(config.ttc_emergency),
        "ttc_safety": ds(config.ttc_safety),
        "headway_min": ds(config.headway_min),
        "min_gap": m(config.min_gap),
        "queue_gap": m(config.queue_gap),
        "vru_stop": m(config.vru_stop_distance),
        "vru_near": m(config.vru_near_distance),
        "static_detect": m(config.static_detect_distance),
        "free_path": m(config.free_path_distance),
    }


def vocabulary_tables() -> str:
    """Integer codes from nsjax.vocab, so the ASP codes can never drift from Python's."""
    lines = [f"tier({t},{i})." for i, t in enumerate(vocab.RULE_TYPES)]
    lines += [f"scode({s},{i})." for i, s in enumerate(vocab.SPEEDS)]
    return "\n".join(lines) + "\n"


def base_program(config) -> str:
    consts = "".join(f"#const k_{k}={v}.\n" for k, v in constants(config).items())
    body = "".join(read_axiom(f) + "\n" for f in AXIOM_FILES)
    return consts + vocabulary_tables() + facts_mod.external_domains(config) + body


SHOW = (
    "#show fired/1. #show acand/4. #show cap/2. #show forbid/1. #show cand/6. #show blocked/6.\n"
    "#show win/6. #show lowered_by/2. #show final_decision/3. #show final_tier/2.\n"
)


def _py(sym: clingo.Symbol):
    if sym.type == clingo.SymbolType.Number:
        return sym.number
    if sym.type == clingo.SymbolType.Function and not sym.arguments:
        return sym.name
    return str(sym)


@dataclasses.dataclass
class Outcome:
    """One solved frame: the decision and the raw material of its trace."""

    action: str
    speed: str
    tier: str
    fired: list
    axiom_suggestions: list  # (name, action, speed, tier)
    rule_suggestions: list  # (rule id, action, speed, tier)
    blocked: list  # (source, name, action, speed, tier)
    winners: list  # (source, name, action, speed, tier)
    caps: list  # (name, rank)
    lowered_by: list
    timing_ms: dict


class Engine:
    """Grounds the base once; decides frames given facts and a compiled rule set.

    A compiled rule set is a tuple of `(rule_id, head_args, body)` strings from
    `nsjax.reasoning.validate`; it is grounded on first use and reused.
    """

    def __init__(self, config, *, extra_base: str = ""):
        self.config = config
        self._extra_base = extra_base
        self.rebuilds = 0
        self._build()

    # --- control lifecycle ---
    def _build(self) -> None:
        t0 = time.perf_counter()
        ctl = clingo.Control(["--warn=none"])
        ctl.add("base", [], base_program(self.config) + SHOW + self._extra_base)
        ctl.add("arbitrate", ["k"], read_axiom(ARBITRATION_FILE))
        ctl.ground([("base", [])])
        lits = {}
        for sa in ctl.symbolic_atoms:
            if sa.is_external:
                sym = sa.symbol
                lits[(sym.name, *(_py(a) for a in sym.arguments))] = sa.literal
        self._ctl = ctl
        self._lits = lits
        self._true: set[int] = set()
        self._parts: dict[tuple, int] = {}
        self._on: dict[int, int] = {}
        self._active: int | None = None
        self.build_ms = (time.perf_counter() - t0) * 1e3
        self.rebuilds += 1

    @property
    def num_parts(self) -> int:
        return len(self._parts)

    def _part(self, rules: tuple) -> tuple[int, float]:
        """Part id of a compiled rule set, grounding it if new; (k, ground ms)."""
        k = self._parts.get(rules)
        if k is not None:
            return k, 0.0
        if len(self._parts) >= int(self.config.rebuild_parts):
            self._build()
        t0 = time.perf_counter()
        k = len(self._parts)
        text = [f"#external on({k})."]
        for rid, head, body in rules:
            text.append(f"xs({k},{rid},{head}) :- on({k}){', ' + body if body else ''}.")
        name = f"rules_{k}"
        self._ctl.add(name, [], "\n".join(text))
        self._ctl.ground([(name, []), ("arbitrate", [clingo.Number(k)])])
        self._on[k] = self._ctl.symbolic_atoms[clingo.Function("on", [clingo.Number(k)])].literal
        self._parts[rules] = k
        return k, (time.perf_counter() - t0) * 1e3

    def literal(self, atom: tuple) -> int:
        try:
            return self._lits[atom]
        except KeyError:
            raise EngineError(f"input atom {atom} is outside the declared fact domains") from None

    # --- per frame ---
    def decide(self, atoms, rules: tuple = ()) -> Outcome:
        """Solves one frame: `atoms` are Facts.atoms, `rules` a compiled rule set."""
        t0 = time.perf_counter()
        k, ground_ms = self._part(tuple(rules))
        t1 = time.perf_counter()
        ctl = self._ctl
        new = {self.literal(a) for a in atoms}
        for lit in self._true - new:
            ctl.assign_external(lit, False)
        for lit in new - self._true:
            ctl.assign_external(lit, True)
        self._true = new
        if self._active != k:
            if self._active is not None:
                ctl.assign_external(self._on[self._active], False)
            ctl.assign_external(self._on[k], True)
            self._active = k
        t2 = time.perf_counter()
        shown = []
        result = ctl.solve(on_model=lambda m: shown.extend(map(str, m.symbols(shown=True))))
        t3 = time.perf_counter()
        if not result.satisfiable:
            raise EngineError("the base program became unsatisfiable: this is a bug in the axioms")
        out = self._read(shown, k)
        out.timing_ms = {"ground": ground_ms + (t2 - t1) * 1e3, "solve": (t3 - t2) * 1e3}
        return out

    @staticmethod
    def _read(shown, k: int) -> Outcome:
        fired, asug, rsug, blocked, winners, caps, lowered = [], [], [], [], [], [], []
        final, tier = [], None
        kk = str(k)
        for atom in shown:
            i = atom.find("(")
            n, args = atom[:i], [int(a) if a.isdigit() else a for a in atom[i + 1:-1].split(",")]
            if n == "fired":
                fired.append(args[0])
            elif n == "acand":
                asug.append(tuple(args))
            elif n == "cap":
                caps.append(tuple(args))
            elif n == "forbid":
                continue
            elif str(args[0]) != kk:
                continue
            elif n == "cand":
                if args[1] == "rule":
                    rsug.append(tuple(args[2:]))
            elif n == "blocked":
                blocked.append(tuple(args[1:]))
            elif n == "win":
                winners.append(tuple(args[1:]))
            elif n == "lowered_by":
                lowered.append(args[1])
            elif n == "final_decision":
                final.append((args[1], args[2]))
            elif n == "final_tier":
                tier = args[1]
        if len(final) != 1 or tier is None:
            raise EngineError(f"expected exactly one final_decision, got {final}: this is a bug in the axioms")
        return Outcome(action=final[0][0], speed=final[0][1], tier=tier, fired=sorted(fired),
                       axiom_suggestions=sorted(asug), rule_suggestions=sorted(rsug), blocked=sorted(blocked),
                       winners=sorted(winners), caps=sorted(caps), lowered_by=sorted(lowered), timing_ms={})
