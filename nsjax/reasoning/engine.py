"""Clingo arbitration: the static base grounded once, per-frame facts switched.

Design (docs/design.md, "Reasoning engine"): parsing and grounding, not
solving, dominate a fresh Clingo run per frame (~2-5 ms). So one `Control`
holds the base (`axioms/*.lp`) grounded once over `#external` input atoms; a
frame only flips the truth of its input atoms (`assign_external` on program
literals) and solves. The base declares every input atom the encoder can emit
(finite integer domains, ~1,700), but every declared atom costs every solve,
so the Control declares only those some ground rule reads, one per class of
interchangeable ones (`InputPlan`: ~180), and a frame's other atoms are
skipped; a pool rule's inputs are declared as it joins. Each distinct
extracted rule is compiled once into the rule pool (`xs(G, Action, Speed,
Type) :- use(G), Body.`, `#external use(G)`) and switched on for the frames
that carry it; when the pool grows, a fresh copy
of the arbitration (`arbitrate(k)`, selected by `#external on(k)`) is
grounded over it and the old copy released. Rules thus change at the
extractor's rate, not per frame (the paper's dual-rate idea). Clingo's solve
time grows with everything ever grounded into a Control (measured ~0.3 us
per ground rule per solve), so past `rebuild_rules` pool rules or
`rebuild_parts` arbitration copies the Control is rebuilt (~10 ms CPU; the
external literals are reused), which also bounds Clingo's memory.

Defence in depth: rules reach the engine only through `validate`, but if
Clingo still fails while adding, grounding or solving extracted rules, the
Control is rebuilt from the rules that worked, each new rule is tried alone,
the failing ones are quarantined (never tried again; reported per frame in
`Outcome.quarantined` with Clingo's message) and the frame is decided
without them, so the engine stays usable for later frames.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import time

import clingo
import clingo.ast

try:  # the C entry points behind Control.assign_external and Control.solve: far less overhead per call on hot paths
    from clingo._internal import _ffi, _handle_error, _lib

    def _assign_all(ctl, off, on) -> None:
        """Sets the literals `off` false and `on` true (one frame's changes: ~100-200 calls, the C call inlined)."""
        call, rep = _lib.clingo_control_assign_external, ctl._rep
        false, true = _lib.clingo_external_type_false, _lib.clingo_external_type_true
        for lit in off:
            if not call(rep, lit, false):
                _handle_error(False)
        for lit in on:
            if not call(rep, lit, true):
                _handle_error(False)

    def _solve_shown(ctl) -> list | None:
        """The shown symbols of the first model as Clingo's integer handles (None: unsatisfiable).

        A handle names one symbol for as long as the Control lives, so the engine parses each shown atom once
        per Control (`Engine._shown_atom`) instead of building and printing Symbol objects every frame.
        """
        handle = _ffi.new("clingo_solve_handle_t**")
        model = _ffi.new("clingo_model_t**")
        if not _lib.clingo_control_solve(
            ctl._rep, _lib.clingo_solve_mode_yield, _ffi.NULL, 0, _ffi.NULL, _ffi.NULL, handle
        ):
            _handle_error(False)
        try:
            if not _lib.clingo_solve_handle_model(handle[0], model):
                _handle_error(False)
            if model[0] == _ffi.NULL:
                return None
            shown, size = _lib.clingo_show_type_shown, _ffi.new("size_t*")
            if not _lib.clingo_model_symbols_size(model[0], shown, size):
                _handle_error(False)
            symbols = _ffi.new("clingo_symbol_t[]", size[0])
            if not _lib.clingo_model_symbols(model[0], shown, symbols, size[0]):
                _handle_error(False)
            return list(symbols)
        finally:
            if not _lib.clingo_solve_handle_close(handle[0]):
                _handle_error(False)

    def _symbol_text(rep) -> str:
        return str(clingo.Symbol(rep))
except ImportError:  # another clingo build: the public API

    def _assign_all(ctl, off, on) -> None:
        for lit in off:
            ctl.assign_external(lit, False)
        for lit in on:
            ctl.assign_external(lit, True)

    def _solve_shown(ctl) -> list | None:
        shown = []
        result = ctl.solve(on_model=lambda m: shown.extend(m.symbols(shown=True)))
        return shown if result.satisfiable else None

    def _symbol_text(sym) -> str:
        return str(sym)


from nsjax import vocab
from nsjax.reasoning import facts as facts_mod

# Forget learnt lemmas and heuristic scores between solve calls: otherwise every frame's lemmas pile up,
# and each later solve (and Clingo's memory) grows with them. Frames are independent problems.
# No decision heuristic: with every input fixed the stratified program is decided by propagation alone (Clingo
# makes no choice), so a heuristic's per-solve set-up over all variables is pure cost (~15 % of a solve).
CLASP_OPTIONS = ("--forget-on-step=varScores,signs,lemmaScores,lemmas", "--heuristic=None")
AXIOM_FILES = ("vocabulary.lp", "safety.lp", "arbitration_base.lp")
ARBITRATION_FILE = "arbitration.lp"


class EngineError(RuntimeError):
    """The engine itself failed (never raised for bad rules: those are quarantined)."""


def read_axiom(name: str) -> str:
    return importlib.resources.files("nsjax.reasoning").joinpath("axioms", name).read_text()


def constants(config) -> dict[str, int]:
    """#const values of the axioms (named k_<key> there), at the facts' resolution (m, deciseconds)."""
    ds = facts_mod.deciseconds
    m = lambda x: int(round(float(x)))
    return {
        "ttc_emergency": ds(config.ttc_emergency),
        "ttc_safety": ds(config.ttc_safety),
        "headway_min": ds(config.headway_min),
        "min_gap": m(config.min_gap),
        "queue_gap": m(config.queue_gap),
        "hold_distance": m(config.hold_distance),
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
    "#show fired/1. #show acand/4. #show cap/2. #show ablocked/4. #show xs/4. #show rblocked/5.\n"
    "#show win/6. #show lowered_by/2. #show final_decision/3. #show final_tier/2.\n"
)


def _py(sym: clingo.Symbol):
    if sym.type == clingo.SymbolType.Number:
        return sym.number
    if sym.type == clingo.SymbolType.Function and not sym.arguments:
        return sym.name
    return str(sym)


def _control(messages: list) -> clingo.Control:
    """A Control whose messages go to `messages` (not to stderr), to be quoted in a quarantine reason."""
    return clingo.Control(
        ["--warn=none", *CLASP_OPTIONS], logger=lambda _code, msg: messages.append(msg), message_limit=20
    )


def _rule_text(g: int, head: str, body: str) -> str:
    return f"#external use({g}).\nxs({g},{head}) :- use({g}){', ' + body if body else ''}."


def _failure(e: Exception, messages: list) -> str:
    said = " ".join(m.strip().splitlines()[0] for m in messages[:2]) if messages else ""
    return f"Clingo failed on this rule ({e}{': ' + said if said else ''}); decided without it"


def _symbol(key: tuple) -> clingo.Symbol:
    """The Symbol of an input atom (predicate, *args)."""
    return clingo.Function(key[0], [clingo.Number(a) if isinstance(a, int) else clingo.Function(a) for a in key[1:]])


def _key(sym: clingo.Symbol) -> tuple:
    """An input atom as the encoder writes it: (predicate, *args)."""
    return (sym.name, *(_py(a) for a in sym.arguments))


def _parse_shown(text: str) -> tuple:
    """(name, args) of a shown atom's text; integer arguments as ints."""
    i = text.find("(")
    return text[:i], tuple(int(a) if a.isdigit() else a for a in text[i + 1 : -1].split(","))


def without_externals(program: str) -> str:
    """`program` with its `#external` statements cut out (located by Clingo's parser; the rest kept as written)."""
    spans = []
    clingo.ast.parse_string(
        program, lambda st: spans.append(st.location) if st.ast_type == clingo.ast.ASTType.External else None
    )
    starts = [0]
    for line in program.split("\n"):
        starts.append(starts[-1] + len(line) + 1)
    out, last = [], 0
    for loc in spans:  # in text order; Clingo counts lines and columns from 1
        a = starts[loc.begin.line - 1] + loc.begin.column - 1
        out.append(program[last:a])
        last = starts[loc.end.line - 1] + loc.end.column - 1
    return "".join(out) + program[last:]


class _Atoms:
    """Clingo observer of a ground program: per rule its head and body atoms (`rules`); the atoms that occur
    other than positively in the body of a normal rule (`pinned`: in heads, negated, in choice or weight
    rules, shown, ...); per atom, the contexts (head, rest of the body) of the normal rules it occurs in."""

    def __init__(self):
        self.rules: list[tuple] = []
        self.defined: dict[int, list] = {}  # atom -> the bodies (atoms) of every rule observed with it in the head
        self.pinned: set[int] = set()
        self.contexts: dict[int, set] = {}

    def _define(self, head, atoms: list) -> None:
        self.rules.append((head, atoms))
        for h in head:
            self.defined.setdefault(h, []).append(atoms)

    def rule(self, choice, head, body) -> None:
        self._define(head, [abs(lit) for lit in body])
        self.pinned.update(head)
        if choice:
            self.pinned.update(abs(lit) for lit in body)
            return
        body, key = frozenset(body), tuple(sorted(head))
        for lit in body:
            if lit > 0:
                self.contexts.setdefault(lit, set()).add((key, body - {lit}))
            else:
                self.pinned.add(-lit)

    def weight_rule(self, choice, head, lower_bound, body) -> None:
        self._define(head, [abs(lit) for lit, _ in body])
        self.pinned.update(head)
        self.pinned.update(abs(lit) for lit, _ in body)

    def output_atom(self, symbol, atom) -> None:
        self.pinned.add(atom)

    def minimize(self, priority, literals) -> None:
        self.pinned.update(abs(lit) for lit, _ in literals)

    def project(self, atoms) -> None:
        self.pinned.update(atoms)

    def assume(self, literals) -> None:
        self.pinned.update(abs(lit) for lit in literals)

    def heuristic(self, atom, type_, bias, priority, condition) -> None:
        self.pinned.add(atom)
        self.pinned.update(abs(lit) for lit in condition)

    def read(self) -> set[int]:
        return set(self.pinned) | set(self.contexts)


class InputPlan:
    """The input atoms Clingo needs for a base program: only those its ground rules read.

    The base declares `#external` every input atom the encoder can emit
    (about 1,700 under the default config), but its ground rules read about
    a third of them: distances and TTCs up to the largest threshold; no
    heading, object speed or stopping distance. An input atom that no ground
    rule reads cannot change an answer set (inputs are not shown), yet each
    declared one costs every solve (a solver variable, an assumption, the
    step's bookkeeping). So the engine's Control grounds `program()`, the
    base with only the read input atoms declared; the others are known
    inputs (`domain`) that a frame's facts may hold and the engine skips. A rule
    joining the pool may read more: the engine first grounds it in a probe
    Control of the whole base over the full domains (`probe`, never solved)
    and declares the input atoms its ground bodies read alongside it
    (`reads` remembers them per rule). Base and arbitration rules never read
    an atom outside `base_read` (that is how it is computed), so declaring
    one later cannot leave a base rule without its instances.

    Interchangeable inputs share one atom: read atoms that occur only
    positively in the bodies of normal rules, each in exactly the same
    contexts (head, rest of the body), form a class (`classes`), e.g. the
    distances 15-29 m of one slot, which the base only compares with 30 m.
    Every rule that reads one member has a twin for each other member, so
    the program where a class is one atom, true when any member is, has the
    same answer set: the Control declares each class's first atom only and a
    frame's member sets it. A pool rule may tell members apart, so before
    one that reads a class joins, the Control is regrounded with that class
    declared atom by atom (`Engine._split`).

    Attributes:
      domain: every declared input atom (predicate, *args) -> its Symbol.
      base_read: the input atoms the ground base and arbitration read or show.
      classes: the base-read atoms in classes of interchangeable ones (a class of one when not).
      class_of: input atom -> its class (base-read atoms only).
      reads: (head, body) of a rule -> the input atoms its ground bodies read.
      instances: (head, body) of a rule -> its ground instances over the full domains (the work it adds to
        every Control it joins; the validator caps an estimate of it, `max_ground_estimate`).
    """

    def __init__(self, full_program: str):
        self.full_program = full_program
        ctl = _control([])
        observer = _Atoms()
        ctl.register_observer(observer)
        ctl.add("base", [], full_program)
        ctl.ground([("base", [])])
        self.domain, self.by_literal = self._inputs(ctl)
        ctl.add("arbitrate", ["k"], read_axiom(ARBITRATION_FILE))
        ctl.ground([("arbitrate", [clingo.Number(0)])])
        read = observer.read()
        self.base_read = tuple(key for lit, key in sorted(self.by_literal.items()) if lit in read)
        # input atoms that occur only positively in normal rules, each in the same contexts: interchangeable
        groups: dict = {}
        for lit, key in sorted(self.by_literal.items()):
            if lit in read:
                sig = None if lit in observer.pinned else frozenset(observer.contexts[lit])
                groups.setdefault(sig if sig is not None else ("pinned", lit), []).append(key)
        self.classes = tuple(tuple(members) for members in groups.values())
        self.class_of = {key: i for i, members in enumerate(self.classes) for key in members}
        self._bare = without_externals(full_program)
        self.reads: dict[tuple[str, str], tuple] = {}
        self.instances: dict[tuple[str, str], int] = {}

    def program(self, split: frozenset = frozenset()) -> str:
        """The base declaring one atom of each class of interchangeable inputs (its first), all of the classes
        in `split` (those some pool rule reads: a rule may tell their atoms apart)."""
        declared = (m for i, members in enumerate(self.classes) for m in (members if i in split else members[:1]))
        return self._bare + "".join(f"#external {self.domain[k]}.\n" for k in declared)

    @staticmethod
    def _inputs(ctl) -> tuple[dict, dict]:
        """(input atom -> Symbol, literal -> input atom) of the externals a Control declares."""
        domain, by_literal = {}, {}
        for sa in ctl.symbolic_atoms:
            if sa.is_external:
                key = _key(sa.symbol)
                domain[key] = sa.symbol
                by_literal[sa.literal] = key
        return domain, by_literal

    def probe(self, messages: list) -> tuple:
        """A Control of the whole base over the full domains whose later groundings are observed:
        (control, observer, literal -> input atom)."""
        ctl = _control(messages)
        ctl.add("base", [], self.full_program)
        ctl.ground([("base", [])])
        by_literal = self.by_literal  # the same text grounds to the same literals; checked on a spread
        items = list(by_literal.items())
        for lit, key in items[:: max(1, len(items) // 16)]:
            sa = ctl.symbolic_atoms[self.domain[key]]
            if sa is None or sa.literal != lit:
                by_literal = self._inputs(ctl)[1]
                break
        observer = _Atoms()
        ctl.register_observer(observer)  # sees only what is grounded from now on: the rules probed
        return ctl, observer, by_literal


_PLANS: dict[str, InputPlan] = {}


def input_plan(full_program: str) -> InputPlan:
    """The `InputPlan` of a base program text (built once per text and process)."""
    plan = _PLANS.get(full_program)
    if plan is None:
        if len(_PLANS) >= 8:  # a few bases (the full one, ablations) per process
            _PLANS.clear()
        plan = _PLANS[full_program] = InputPlan(full_program)
    return plan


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
    quarantined: list = dataclasses.field(default_factory=list)  # (rule id, reason): rules Clingo failed on


# --- helpers of the Engine: functions of their arguments, no engine state ---
def _declared_atoms(plan: InputPlan, split: frozenset) -> list:
    """The input atoms a Control declares: every member of a split class, the first of any other."""
    return [m for i, members in enumerate(plan.classes) for m in (members if i in split else members[:1])]


def _lits_match(ctl, plan: InputPlan, split: frozenset, lits: dict) -> bool:
    """Grounding the same base gives the same literals; check a spread of the declared atoms to be sure."""
    declared = _declared_atoms(plan, split)
    for key in declared[:: max(1, len(declared) // 16)]:
        sa = ctl.symbolic_atoms[_symbol(key)]
        if sa is None or sa.literal != lits[key]:
            return False
    return True


def _literal_table(ctl, plan: InputPlan, split: frozenset) -> dict:
    """Input atom -> the literal standing for it in `ctl` (0 when no ground rule reads it)."""
    table = dict.fromkeys(plan.domain, 0)
    for sa in ctl.symbolic_atoms:
        if sa.is_external:
            table[_key(sa.symbol)] = sa.literal
    for i, members in enumerate(plan.classes):  # a class not split: its members set its first atom
        if i not in split:
            table.update(dict.fromkeys(members[1:], table[members[0]]))
    return table


def _classes_told_apart(plan: InputPlan, reads) -> set:
    """Classes of interchangeable inputs (more than one member) whose atoms the rules' `reads` name."""
    touched = {plan.class_of[a] for atoms in reads for a in atoms if a in plan.class_of}
    return {i for i in touched if len(plan.classes[i]) > 1}


def _inputs_under(body: list, defined: dict, by_literal: dict) -> set:
    """The input atoms a ground body reads, directly or through the auxiliary atoms Clingo defines for the
    probed rules (e.g. `not lead(_)` reads every lead(S) through one); base atoms are defined from inputs
    the Control always declares, so the walk stops at them (the probe observes only the rules' steps)."""
    out, seen, todo = set(), set(), list(body)
    while todo:
        atom = todo.pop()
        if atom in seen:
            continue
        seen.add(atom)
        if atom in by_literal:
            out.add(by_literal[atom])
        else:
            for b in defined.get(atom, ()):
                todo.extend(b)
    return out


def _reads_of_ground_rules(observer, use: dict, by_literal: dict) -> tuple[dict, dict]:
    """(rule -> input atoms its ground bodies read, rule -> ground instances) from the probe's observed rules;
    `use` maps the literal of each probed rule's use(g) to the rule."""
    found: dict = {key: set() for key in use.values()}
    instances = dict.fromkeys(use.values(), 0)
    for _, body in observer.rules:  # each ground body of rule g holds use(g)
        for lit in body:
            if lit in use:
                instances[use[lit]] += 1
                found[use[lit]].update(_inputs_under(body, observer.defined, by_literal))
    return found, instances


def _unseen_rules(rules: tuple, pool: dict, quarantined: dict) -> list:
    """(head, body) of the rules neither in the pool nor quarantined, each once, in order."""
    return list(dict.fromkeys((h, b) for _, h, b in rules if (h, b) not in pool and (h, b) not in quarantined))


def _clingo_safe_text(text: str) -> bool:
    """ASCII without NUL (see validate.whitelist._NOT_PRINTABLE_ASCII): anything else never reaches Clingo."""
    return text.isascii() and "\x00" not in text


def _rule_id(local: dict, g) -> str:
    """The frame's id of rule g (r1, r2, ...), or g<g> for a pool rule this frame did not pass."""
    return local.get(str(g), f"g{g}")


def _fails_alone(head: str, body: str) -> str | None:
    """Why Clingo fails on one rule by itself (a small Control without the base), or None."""
    messages: list[str] = []
    try:
        ctl = _control(messages)
        ctl.add("r", [], _rule_text(0, head, body))
        ctl.ground([("r", [])])
    except RuntimeError as e:
        return _failure(e, messages)
    return None


class Engine:
    """Grounds the base once; decides frames given facts and a compiled rule set.

    A compiled rule set is a tuple of `(rule_id, head_args, body)` strings from
    `nsjax.reasoning.validate`; it is grounded on first use and reused.
    """

    def __init__(self, config, *, extra_base: str = ""):
        self.config = config
        self._extra_base = extra_base
        self.rebuilds = 0  # Controls rebuilt for the pool limits
        self.builds = 0  # Controls built, for any reason (the first, rebuilds, regroundings that split classes)
        self._split: frozenset = frozenset()  # classes of interchangeable inputs declared atom by atom
        self._lits_cache = None
        self.quarantined: dict[tuple[str, str], str] = {}  # (head, body) -> why Clingo could not take it
        self._messages: list[str] = []
        self._build()

    # --- control lifecycle ---
    def base_program(self) -> str:
        """The static base this engine grounds (a subclass may change it, e.g. remove an axiom)."""
        return base_program(self.config)

    def _build(self, keep=(), counted: bool = True) -> None:
        """A fresh Control: the base, then the rules in `keep` ((head, body) pairs) under one arbitration copy.

        The Control declares only the input atoms some ground rule reads, one per class of interchangeable ones
        (`InputPlan`); `_lits` maps every input atom of the base's domains to the literal that stands for it
        (its own, or its class's first atom's), 0 for those no ground rule of this Control reads.
        """
        t0 = time.perf_counter()
        self._messages = []
        plan = self._plan = input_plan(self.base_program() + SHOW + self._extra_base)
        ctl = _control(self._messages)
        ctl.add("base", [], plan.program(self._split))
        ctl.add("arbitrate", ["k"], read_axiom(ARBITRATION_FILE))
        ctl.ground([("base", [])])
        lits = self._lits_cache
        if lits is None or lits[:2] != (plan, self._split) or not _lits_match(ctl, plan, self._split, lits[2]):
            lits = self._lits_cache = (plan, self._split, _literal_table(ctl, plan, self._split))
        self._ctl = ctl
        self._lits = dict(lits[2])
        self._probe = None  # (control, observer, literal -> input atom, messages), built when a new rule needs it
        self._shown: dict = {}  # Clingo's handle of a shown symbol -> (name, args), valid while this Control lives
        self._true: set[int] = set()
        self._pool: dict[tuple[str, str], int] = {}  # (head, body) -> global rule number g
        self._copies = 0  # arbitration copies grounded into this Control
        self._arb: int | None = None  # literal of on(k) of the live arbitration copy
        self._add_rules(list(dict.fromkeys(keep)))
        self.build_ms = (time.perf_counter() - t0) * 1e3
        self.builds += 1
        self.rebuilds += counted  # a regrounding to split classes is no rebuild of the pool limits

    @property
    def num_rules(self) -> int:
        """Distinct rules grounded into the current Control."""
        return len(self._pool)

    def _ensure_arbitration(self, new_parts: list | None = None) -> None:
        """Grounds new rules (each once, guarded by #external use(g)) and a fresh arbitration copy over the pool."""
        k = self._copies
        self._copies += 1
        parts = list(new_parts or []) + [("arbitrate", [clingo.Number(k)])]
        self._ctl.ground(parts)
        if self._arb is not None:
            self._ctl.release_external(self._arb)  # the old copy no longer sees every rule
        self._arb = self._ctl.symbolic_atoms[clingo.Function("on", [clingo.Number(k)])].literal
        self._ctl.assign_external(self._arb, True)
        self._arb_k = k

    def _add_rules(self, missing: list) -> None:
        """Grounds unseen rules into the pool (each once, guarded by #external use(g)) and a new arbitration copy.

        The pool learns the rules only once Clingo has taken them (a failure leaves no half-known rule).
        """
        numbered = {key: len(self._pool) + i for i, key in enumerate(missing)}
        parts, declare = [], []
        if numbered:
            name = f"rules_{self._copies}"
            text = "\n".join(_rule_text(g, h, b) for (h, b), g in numbered.items())
            reads = self._rule_reads(numbered, text)
            split = _classes_told_apart(self._plan, reads.values()) - self._split
            if split:  # these rules may tell the members of a class apart: reground with them atom by atom
                self._split |= split
                self._build(keep=list(self._pool) + list(numbered), counted=False)
                return
            declare = list(dict.fromkeys(a for key in numbered for a in reads[key] if not self._lits[a]))
            # the input atoms these rules read that the Control lacks, declared after the rules (Clingo's messages
            # about the rule text keep their line numbers)
            self._ctl.add(name, [], text + "".join(f"\n#external {self._plan.domain[a]}." for a in declare))
            parts.append((name, []))
        self._ensure_arbitration(parts)
        atoms = self._ctl.symbolic_atoms
        for a in declare:
            self._lits[a] = atoms[self._plan.domain[a]].literal
        for key, g in numbered.items():
            self._lits[("use", g)] = atoms[clingo.Function("use", [clingo.Number(g)])].literal
            self._pool[key] = g

    def _rule_reads(self, numbered: dict, text: str) -> dict:
        """The input atoms each rule's ground bodies read ((head, body) -> atoms), grounding `text` (the
        rules numbered g as in `numbered`) in the probe for rules not seen before. Raises what Clingo raises
        on `text`, its messages in `_messages` as the engine's Control would have logged them."""
        plan = self._plan
        todo = [key for key in numbered if key not in plan.reads]
        if todo:
            if self._probe is None:  # tied to this Control: its rule numbers g never repeat in the probe
                messages: list[str] = []
                ctl, observer, by_literal = plan.probe(messages)
                self._probe = (ctl, observer, by_literal, messages)
            ctl, observer, by_literal, messages = self._probe
            observer.rules.clear()
            messages.clear()
            try:
                ctl.add(f"rules_{len(self._pool)}", [], text)
                ctl.ground([(f"rules_{len(self._pool)}", [])])
            except RuntimeError:
                self._messages.extend(messages)
                self._probe = None  # not to be trusted after a failure
                raise
            use = {
                ctl.symbolic_atoms[clingo.Function("use", [clingo.Number(numbered[key])])].literal: key for key in todo
            }
            found, instances = _reads_of_ground_rules(observer, use, by_literal)
            if len(plan.reads) > 4096:  # bounded memory in long runs; a forgotten rule is simply probed again
                plan.reads.clear()
                plan.instances.clear()
            for key in todo:
                plan.reads[key] = tuple(sorted(found[key], key=repr))
                plan.instances[key] = instances[key]
        return {key: plan.reads[key] for key in numbered}

    def _quarantine(self, keep: list, missing: list, error: Exception) -> None:
        """After a Clingo failure: a fresh Control with the rules that worked, then each new rule on its own."""
        first = _failure(error, list(self._messages))
        self._build(keep=keep)
        survivors = []
        for key in missing:
            reason = _fails_alone(*key)
            if reason is None:
                survivors.append(key)
            else:
                self.quarantined[key] = reason
        if not survivors:
            return
        try:
            self._add_rules(survivors)
        except RuntimeError:  # fine alone, not together with the rest: keep none of them
            for key in survivors:
                self.quarantined[key] = first
            self._build(keep=keep)

    def _rule_numbers(self, rules: tuple) -> tuple[list[int], float]:
        """Global numbers of the rules, grounding the unseen ones; (numbers, ground ms).

        A released arbitration copy still slows every solve, so once `rebuild_parts`
        copies exist the Control is rebuilt with the whole pool under a single copy;
        past `rebuild_rules` pool rules it is rebuilt with the current rules only.
        """
        missing = _unseen_rules(rules, self._pool, self.quarantined)
        if len(self.quarantined) > 4096:  # bounded memory in long runs; a forgotten rule is simply tried again
            self.quarantined.clear()
        for h, b in missing:
            if not _clingo_safe_text(h + b):
                self.quarantined[(h, b)] = "not ASCII text; decided without it"
        missing = [key for key in missing if key not in self.quarantined]
        if not missing:
            return self._numbers(rules), 0.0
        t0 = time.perf_counter()
        pool_before = list(self._pool)
        try:
            if len(self._pool) + len(missing) > int(self.config.rebuild_rules):
                pool_before = [(h, b) for _, h, b in rules if (h, b) in self._pool]
                self._build(keep=pool_before + missing)
            elif self._copies >= int(self.config.rebuild_parts):
                self._build(keep=pool_before + missing)
            else:
                self._add_rules(missing)
        except RuntimeError as e:
            self._quarantine(pool_before, missing, e)
        return self._numbers(rules), (time.perf_counter() - t0) * 1e3

    def _numbers(self, rules: tuple) -> list[int | None]:
        """Each rule's global number g in the pool; None for a rule not grounded (quarantined)."""
        return [self._pool.get((h, b)) for _, h, b in rules]

    def ground_instances(self, head: str, body: str) -> int | None:
        """Ground instances of a compiled rule over the full fact domains, as probed when it joined the pool;
        None for a rule not probed (never seen, quarantined, or forgotten past the cache bound)."""
        return self._plan.instances.get((head, body))

    def literal(self, atom: tuple) -> int:
        """The program literal standing for an input atom (its class's when it has interchangeable twins); 0 when
        no ground rule reads it (Clingo need not know it)."""
        try:
            return self._lits[atom]
        except KeyError:
            raise EngineError(f"input atom {atom} is outside the declared fact domains") from None

    # --- per frame ---
    def decide(self, atoms, rules: tuple = ()) -> Outcome:
        """Solves one frame: `atoms` are Facts.atoms, `rules` a compiled rule set ((rule id, head, body), ...).

        Rules Clingo fails on are left out and listed in `Outcome.quarantined`; this never raises for a rule.
        """
        rules = tuple(rules)
        numbers, ground_ms = self._rule_numbers(rules)
        try:
            out = self._solve(atoms, rules, numbers, ground_ms)
        except RuntimeError as e:  # Clingo failed while solving with these rules on: decide without all of them
            if not rules:
                raise
            reason = _failure(e, list(self._messages))
            for _, h, b in rules:
                self.quarantined.setdefault((h, b), reason)
            self._build(keep=[k for k in self._pool if k not in self.quarantined])
            numbers = [None] * len(rules)
            out = self._solve(atoms, rules, numbers, ground_ms)
        out.quarantined = [(rid, self.quarantined[(h, b)]) for rid, h, b in rules if (h, b) in self.quarantined]
        return out

    def _solve(self, atoms, rules: tuple, numbers: list, ground_ms: float) -> Outcome:
        t1 = time.perf_counter()
        ctl, lits = self._ctl, self._lits
        try:
            new = {lits[a] for a in atoms}
        except (KeyError, TypeError):
            new = {self.literal(a) for a in atoms}  # raises EngineError naming the atom
        new.discard(0)  # atoms no ground rule reads
        new.update(lits[("use", g)] for g in numbers if g is not None)
        _assign_all(ctl, self._true - new, new - self._true)
        self._true = new
        t2 = time.perf_counter()
        shown = _solve_shown(ctl)
        t3 = time.perf_counter()
        if shown is None:
            raise EngineError("the base program became unsatisfiable: this is a bug in the axioms")
        local = {str(g): rid for g, (rid, _, _) in zip(numbers, rules) if g is not None}
        out = self._read(map(self._shown_atom, shown), self._arb_k, local)
        out.timing_ms = {"ground": ground_ms + (t2 - t1) * 1e3, "solve": (t3 - t2) * 1e3}
        return out

    def _shown_atom(self, sym) -> tuple:
        """(name, args) of a shown symbol, parsed from its text once per Control."""
        hit = self._shown.get(sym)
        if hit is None:
            hit = self._shown[sym] = _parse_shown(_symbol_text(sym))
        return hit

    @staticmethod
    def _read(shown, k: int, local: dict) -> Outcome:
        """The Outcome of a model's shown atoms ((name, args) pairs) under arbitration copy k."""
        fired, asug, rsug, blocked, winners, caps, lowered = [], [], [], [], [], [], []
        final, tier = [], None
        kk = str(k)
        for n, args in shown:
            if n == "fired":
                fired.append(args[0])
            elif n == "acand":
                asug.append(tuple(args))
            elif n == "cap":
                caps.append(tuple(args))
            elif n == "ablocked":
                blocked.append(("axiom", *args))
            elif n == "xs":
                rsug.append((_rule_id(local, args[0]), *args[1:]))
            elif str(args[0]) != kk:
                continue
            elif n == "rblocked":
                blocked.append(("rule", _rule_id(local, args[1]), *args[2:]))
            elif n == "win":
                src = args[1]
                winners.append((src, _rule_id(local, args[2]) if src == "rule" else args[2], *args[3:]))
            elif n == "lowered_by":
                lowered.append(args[1])
            elif n == "final_decision":
                final.append((args[1], args[2]))
            elif n == "final_tier":
                tier = args[1]
        if len(final) != 1 or tier is None:
            raise EngineError(f"expected exactly one final_decision, got {final}: this is a bug in the axioms")
        return Outcome(
            action=final[0][0],
            speed=final[0][1],
            tier=tier,
            fired=sorted(fired),
            axiom_suggestions=sorted(asug),
            rule_suggestions=sorted(rsug),
            blocked=sorted(blocked),
            winners=sorted(winners),
            caps=sorted(caps),
            lowered_by=sorted(lowered),
            timing_ms={},
        )
