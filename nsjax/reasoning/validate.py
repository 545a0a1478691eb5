"""Rule validation before anything reaches the engine: Clingo's own parser and a whitelist visitor.

Each statement of a rule text is parsed by `clingo.ast` (the grammar Clingo
itself uses, so nothing this module accepts can fail to parse later) and
accepted only if every node of its syntax tree is on a whitelist:
`suggestion(Action, Speed, Type) :- L1, ..., Ln.` (or the bare fact
`suggestion(Action, Speed, Type).`), the head over constants of
`nsjax.vocab`, each body literal one of
  * `p(t1, ..., tn)` or `not p(...)` for a fact predicate of
    `facts.FACT_PREDICATES` (negated `object/8` is not allowed), with simple
    terms (variables, `_`, integers, constants checked per argument);
  * a comparison `E1 op E2`, op in < <= > >= = !=, E an arithmetic
    expression over variables, integers and constants with + - * and unary -.
Every variable must be bound by a positive literal (safety). Everything else
is rejected with a reason, statement by statement: directives (`#script`,
which would run code inside Clingo, `#include`, `#external`, `#const`,
`#show`, `#minimize`, ...), weak constraints, integrity constraints,
choice rules, aggregates, conditional literals, disjunction, pools,
intervals, function terms, strings, other heads, and anything Clingo cannot
parse (with Clingo's message).
A rejected rule is quarantined (reported), never fatal. Caps: text size,
statements examined, rule count, characters per rule, body literals, object
literals, estimated ground size (see `reasoning/config.py` and docs/guarantees.md).

A claimed emergency / safety / legal type is a lever for attack, so it is
kept only when the suggestion is cautious (emergency: emergency_stop or
yield at zero; safety and legal: speed zero, creep or slow and no lane
change); otherwise the rule is demoted to efficiency and the demotion is
recorded. Compiled rules are rendered from the syntax tree (never copied
from the text) over the engine's internal predicates (object/8 split per
field) with renamed variables, so they cannot capture the axioms'.
"""

from __future__ import annotations

import dataclasses
import re

import clingo
from clingo import ast as cast

from nsjax import vocab
from nsjax.reasoning import facts as F

# Where the statement scanner stops to look: strings, comments, statement ends, script blocks.
_SPECIAL = re.compile(r'"|%\*|%|\.\.|\.|#script\b')
_STRING_END = re.compile(r'(?:[^"\\\n]|\\.)*"')
_SCRIPT_END = re.compile(r"#end\s*\.")
_DIRECTIVE = re.compile(r"#[A-Za-z_]+")
# ASP text is printable ASCII: anything else is refused before Clingo sees it (a NUL would end Clingo's
# C string early, and Clingo 5.8 aborts the process when its message quoting a non-ASCII byte is not UTF-8).
_NOT_PRINTABLE_ASCII = re.compile(r"[^\x20-\x7e\t\n\r]")
_CLINGO_MESSAGE = re.compile(r"^<string>:(\d+):(\d+)(?:-\d+(?::\d+)?)?: (?:error|info|warning): ")
_DIRECTIVE_REASONS = {
    "#script": "#script is not allowed: it would run code inside Clingo",
    "#include": "#include is not allowed: it would read a file",
    "#external": "#external is not allowed: inputs are declared by the engine only",
    "#const": "#const is not allowed: thresholds come from the configuration",
    "#show": "#show is not allowed: the engine decides what is shown",
    "#program": "#program is not allowed",
    "#minimize": "optimisation statements (#minimize) are not allowed",
    "#maximize": "optimisation statements (#maximize) are not allowed",
    "#minimise": "optimisation statements (#minimise) are not allowed",
    "#maximise": "optimisation statements (#maximise) are not allowed",
    "#heuristic": "#heuristic is not allowed",
    "#project": "#project is not allowed",
    "#edge": "#edge is not allowed",
    "#defined": "#defined is not allowed",
    "#theory": "#theory is not allowed",
    "#count": "aggregates (#count) are not allowed",
    "#sum": "aggregates (#sum) are not allowed",
    "#min": "aggregates (#min) are not allowed",
    "#max": "aggregates (#max) are not allowed",
}
CAUTIOUS_SPEEDS = ("zero", "creep", "slow")
LANE_CHANGES = ("change_lane_left", "change_lane_right")

# Internal predicate of each object/8 argument (argument 0 is the id).
_OBJECT_FIELDS = (None, "o_cat", "o_dist", "o_speed", "o_head", "o_pos", "o_attr", "o_ttc")


def _arg_domains(config) -> dict:
    """Allowed constants (a set) or integer range (lo, hi) of each argument kind; sizes for estimates."""
    k = int(config.max_objects)
    return {
        "id": (1, k),
        "category": set(vocab.CATEGORIES),
        "distance": (0, F.MAX_DISTANCE),
        "speed": (0, F.MAX_SPEED),
        "heading": set(F.HEADINGS),
        "rel_pos": set(F.REL_POS),
        "attribute": set(F.ATTRIBUTES),
        "ttc": ((0, F.MAX_TTC), {"none"}),
        "side": set(F.SIDES),
        "command": set(vocab.COMMANDS),
        "speed_class": set(F.SPEED_CLASSES),
        "headway": (0, F.MAX_HEADWAY),
        "stop_distance": (0, F.MAX_STOP_DISTANCE),
    }


# predicate/arity -> argument kinds.
_SIGNATURES = {
    ("object", 8): F.OBJECT_ARGS,
    ("in_path", 1): ("id",),
    ("entering_path", 1): ("id",),
    ("within_stop", 1): ("id",),
    ("lead", 1): ("id",),
    ("passable", 2): ("id", "side"),
    ("ego_speed", 1): ("speed",),
    ("command", 1): ("command",),
    ("current_speed", 1): ("speed_class",),
    ("headway", 1): ("headway",),
    ("stop_distance", 1): ("stop_distance",),
    ("left_lane_free", 0): (),
    ("right_lane_free", 0): (),
    ("side_clear", 1): ("side",),
    ("speed_limit", 1): ("speed",),
    ("limit_class", 1): ("speed_class",),
    ("sharp_curve", 0): (),
    ("lead_pulling_away", 0): (),
    ("path_bends", 1): ("side",),
    ("ego_accelerating", 0): (),
    ("ego_braking", 0): (),
    ("ego_stopping", 0): (),
    ("unsafe_speed", 1): ("speed_class",),
}
assert set(_SIGNATURES) == set(F.FACT_PREDICATES)


class RuleError(ValueError):
    """Why one rule was rejected (caught and recorded, never fatal)."""


@dataclasses.dataclass(frozen=True)
class Rule:
    """An accepted rule.

    Attributes:
      text: the statement as written (comments stripped).
      rule_id: r1, r2, ... in order of acceptance.
      head: "Action,Speed,Type" with the effective type.
      body: compiled body over the engine's internal predicates ("" if none).
      claimed: the type as written; differs from the effective one when demoted.
      source: who wrote it (extractor source or "user").
    """

    text: str
    rule_id: str
    action: str
    speed: str
    tier: str
    claimed: str
    body: str
    source: str

    @property
    def head(self) -> str:
        return f"{self.action},{self.speed},{self.tier}"

    def compiled(self) -> tuple[str, str, str]:
        return (self.rule_id, self.head, self.body)


@dataclasses.dataclass
class Validation:
    """Accepted rules, rejections [{rule, reason}] and demotions [{rule, claimed, type, reason}]."""

    rules: list
    rejected: list
    demoted: list

    def compiled(self) -> tuple:
        return tuple(r.compiled() for r in self.rules)


_WEIGHTS = re.compile(r"\s*\[")

_STATEMENT_REASONS = {  # clingo.ast statement type -> why it is refused
    "Definition": _DIRECTIVE_REASONS["#const"],
    "ShowSignature": _DIRECTIVE_REASONS["#show"],
    "ShowTerm": _DIRECTIVE_REASONS["#show"],
    "Script": _DIRECTIVE_REASONS["#script"],
    "External": _DIRECTIVE_REASONS["#external"],
    "Program": _DIRECTIVE_REASONS["#program"],
    "Minimize": "weak constraints (optimisation statements) are not allowed",
    "Heuristic": _DIRECTIVE_REASONS["#heuristic"],
    "Edge": _DIRECTIVE_REASONS["#edge"],
    "ProjectAtom": _DIRECTIVE_REASONS["#project"],
    "ProjectSignature": _DIRECTIVE_REASONS["#project"],
    "Defined": _DIRECTIVE_REASONS["#defined"],
    "TheoryDefinition": _DIRECTIVE_REASONS["#theory"],
}
# clingo.ast stores operators and signs as plain ints: compare with the enums' values.
_AGGREGATE_NAMES = {cast.AggregateFunction.Count: "#count", cast.AggregateFunction.Sum: "#sum",
                    cast.AggregateFunction.SumPlus: "#sum+", cast.AggregateFunction.Min: "#min",
                    cast.AggregateFunction.Max: "#max"}
_COMPARISONS = {cast.ComparisonOperator.LessThan: "<", cast.ComparisonOperator.LessEqual: "<=",
                cast.ComparisonOperator.GreaterThan: ">", cast.ComparisonOperator.GreaterEqual: ">=",
                cast.ComparisonOperator.Equal: "=", cast.ComparisonOperator.NotEqual: "!="}
_ARITHMETIC = {cast.BinaryOperator.Plus: "+", cast.BinaryOperator.Minus: "-", cast.BinaryOperator.Multiplication: "*"}


def _scan(text: str) -> list[tuple[str, str | None]]:
    """(statement, early rejection reason or None) pairs of an ASP text, comments removed.

    One left-to-right pass (every search resumes where the last one stopped), so the
    time is linear in the text: no pattern rescans the rest of the text per comment.
    `#script ... #end.` blocks stay whole; a '.' inside a string or `..` ends nothing.
    """
    out: list[tuple[str, str | None]] = []
    buf: list[str] = []
    pos, n = 0, len(text)

    def flush():
        s = "".join(buf).strip()
        buf.clear()
        if s:
            out.append((s, None))

    while pos < n:
        m = _SPECIAL.search(text, pos)
        if m is None:
            buf.append(text[pos:])
            break
        tok = m.group(0)
        buf.append(text[pos:m.start()])
        if tok == '"':
            e = _STRING_END.match(text, m.end())
            end = e.end() if e else n if (nl := text.find("\n", m.end())) < 0 else nl  # unterminated: Clingo says so
            buf.append(text[m.start():end])
            pos = end
        elif tok == "%*":
            close = text.find("*%", m.end())
            if close < 0:
                flush()
                line = text.count("\n", 0, m.start()) + 1
                out.append((text[m.start():m.start() + 40], f"unterminated block comment: '%*' on line {line} has no '*%'"))
                return out
            buf.append(" ")
            pos = close + 2
        elif tok == "%":
            nl = text.find("\n", m.end())
            buf.append(" ")
            pos = n if nl < 0 else nl
        elif tok == "..":
            buf.append(tok)
            pos = m.end()
        elif tok == "#script":
            flush()
            e = _SCRIPT_END.search(text, m.end())
            end = e.end() if e else n
            out.append((text[m.start():end].strip(), None))
            pos = end
        else:  # '.': the end of a statement (weak-constraint / heuristic weights belong to it)
            end = m.end()
            w = _WEIGHTS.match(text, end)
            if w:
                close = text.find("]", w.end())
                end = n if close < 0 else close + 1
            buf.append(text[m.start():end])
            flush()
            pos = end
    flush()
    return out


def split_statements(text: str) -> list[str]:
    """Statements of an ASP text, comments removed; #script blocks kept whole."""
    return [s for s, _ in _scan(text)]


def _type(node) -> str:
    return node.ast_type.name


def _clingo_reason(messages: list[str]) -> str:
    """Clingo's first parser message without its '<string>:' prefix."""
    if not messages:
        return "Clingo cannot parse it"
    first = messages[0].strip().splitlines()[0]
    m = _CLINGO_MESSAGE.match(first)
    where = f" (column {m.group(2)})" if m else ""
    return f"Clingo cannot parse it: {first[m.end():] if m else first}{where}"


def _symbol_term(sym: clingo.Symbol):
    if sym.type == clingo.SymbolType.Number:
        return ("num", sym.number)
    if sym.type == clingo.SymbolType.Function and not sym.arguments and sym.name and sym.positive:
        return ("id", sym.name)
    if sym.type == clingo.SymbolType.String:
        raise RuleError("strings are not allowed")
    if sym.type in (clingo.SymbolType.Supremum, clingo.SymbolType.Infimum):
        raise RuleError("#sup and #inf are not allowed")
    raise RuleError(f"the term {sym} is not allowed")


def _refuse_term(t, where: str):
    kind = _type(t)
    if kind == "Interval":
        raise RuleError("intervals (..) are not allowed")
    if kind == "Pool":
        raise RuleError("pools (a;b) are not allowed")
    if kind == "Function":
        if t.external:
            raise RuleError(f"external functions (@{t.name}) are not allowed")
        raise RuleError(f"function term {t.name or 'tuple'}(...) is not allowed {where}")
    if kind in ("BinaryOperation", "UnaryOperation"):
        raise RuleError(f"the operator in {t} is not allowed {where}")
    raise RuleError(f"{kind} terms ({t}) are not allowed {where}")


def _simple_term(t):
    """An atom argument: variable, '_', integer, -integer or constant."""
    kind = _type(t)
    if kind == "Variable":
        return ("var", t.name)
    if kind == "SymbolicTerm":
        return _symbol_term(t.symbol)
    if kind == "Function" and not t.arguments and not t.external and t.name:
        return ("id", t.name)
    if (kind == "UnaryOperation" and t.operator_type == cast.UnaryOperator.Minus and _type(t.argument) == "SymbolicTerm"
            and t.argument.symbol.type == clingo.SymbolType.Number):
        return ("num", -t.argument.symbol.number)
    _refuse_term(t, "as an argument")


def _expression(t):
    """A comparison side: integers, variables, constants, + - * and unary minus."""
    kind = _type(t)
    if kind == "Variable":
        if t.name == "_":
            raise RuleError("'_' cannot be used in a comparison")
        return ("var", t.name)
    if kind == "SymbolicTerm":
        return _symbol_term(t.symbol)
    if kind == "Function" and not t.arguments and not t.external and t.name:
        return ("id", t.name)
    if kind == "BinaryOperation" and t.operator_type in _ARITHMETIC:
        return ("bin", _ARITHMETIC[t.operator_type], _expression(t.left), _expression(t.right))
    if kind == "UnaryOperation" and t.operator_type == cast.UnaryOperator.Minus:
        return ("neg", _expression(t.argument))
    _refuse_term(t, "in a comparison")


def _atom(symbolic_atom, where: str):
    """(name, args) of a symbolic atom `p` or `p(t1, ..., tn)`."""
    t = symbolic_atom.symbol
    kind = _type(t)
    if kind == "Function" and not t.external and t.name:
        return t.name, [_simple_term(a) for a in t.arguments]
    if kind == "SymbolicTerm" and t.symbol.type == clingo.SymbolType.Function and t.symbol.positive:
        return t.symbol.name, [_symbol_term(a) for a in t.symbol.arguments]
    if kind == "UnaryOperation":
        raise RuleError(f"classical negation (-p) is not allowed {where}")
    if kind == "Pool":
        raise RuleError(f"pools (a;b) are not allowed {where}")
    _refuse_term(t, where)


def _comparisons(atom) -> list:
    """Pairwise comparisons of a comparison atom (a chain `A < B < C` gives two)."""
    if hasattr(atom, "guards"):  # clingo >= 5.7: term, guards
        left, pairs = atom.term, [(g.comparison, g.term) for g in atom.guards]
    else:  # clingo 5.5-5.6: comparison, left, right
        left, pairs = atom.left, [(atom.comparison, atom.right)]
    out, lhs = [], _expression(left)
    for op, term in pairs:
        rhs = _expression(term)
        out.append(("cmp", _COMPARISONS[op], lhs, rhs))
        lhs = rhs
    return out


def _body_literal(lit) -> list:
    kind = _type(lit)
    if kind == "ConditionalLiteral":
        raise RuleError("conditional literals (a : b) are not allowed")
    if kind != "Literal":
        raise RuleError(f"{kind} is not allowed in a body")
    sign, atom = lit.sign, lit.atom
    akind = _type(atom)
    if sign == cast.Sign.DoubleNegation:
        raise RuleError("double negation is not allowed")
    if akind == "SymbolicAtom":
        name, args = _atom(atom, "in a body")
        return [("atom", sign == cast.Sign.Negation, name, args)]
    if akind == "Comparison":
        if sign != cast.Sign.NoSign:
            raise RuleError("a negated comparison is not allowed: write the opposite comparison")
        return _comparisons(atom)
    if akind == "BodyAggregate":
        raise RuleError(f"aggregates ({_AGGREGATE_NAMES.get(atom.function, '#aggregate')}) are not allowed")
    if akind == "Aggregate":
        raise RuleError("choice rules and aggregates are not allowed")
    if akind == "BooleanConstant":
        raise RuleError("#true and #false are not allowed")
    raise RuleError(f"{akind} is not allowed in a body")


def _head(head) -> tuple[str, list]:
    kind = _type(head)
    if kind == "Disjunction":
        raise RuleError("disjunctive heads are not allowed")
    if kind in ("Aggregate", "HeadAggregate"):
        raise RuleError("choice rules and aggregates are not allowed")
    if kind != "Literal":
        raise RuleError(f"a {kind} head is not allowed")
    if _type(head.atom) == "BooleanConstant":
        raise RuleError("integrity constraints (rules without a head) are not allowed: they can make a frame unsatisfiable")
    if head.sign != cast.Sign.NoSign or _type(head.atom) != "SymbolicAtom":
        raise RuleError("head must be suggestion(Action, Speed, Type)")
    return _atom(head.atom, "in the head")


_PARSED: dict[str, tuple] = {}  # statement text -> _interpret's result (depends on the text only, not the config)
_PARSED_MAX = 8192


def _interpret(statements: list) -> tuple:
    """("ok", head name, head args, body literals) or ("error", reason) from Clingo's statements of one text."""
    # Clingo opens every text with an implicit `#program base.`; a written one was refused before parsing.
    statements = [s for s in statements if _type(s) != "Comment"]
    if statements and _type(statements[0]) == "Program" and statements[0].name == "base":
        statements = statements[1:]
    if len(statements) != 1:
        return ("error", f"one statement expected, Clingo read {len(statements)}")
    stmt = statements[0]
    kind = _type(stmt)
    try:
        if kind != "Rule":
            raise RuleError(_STATEMENT_REASONS.get(kind, f"{kind} statements are not allowed"))
        name, args = _head(stmt.head)
        lits = [x for lit in stmt.body for x in _body_literal(lit)]
    except RuleError as e:
        return ("error", str(e))
    return ("ok", name, tuple(args), tuple(lits))


def _remember(text: str, parsed: tuple) -> tuple:
    if len(_PARSED) >= _PARSED_MAX:
        _PARSED.clear()
    _PARSED[text] = parsed
    return parsed


def _parse_statement(text: str) -> tuple:
    """Clingo's parse of one statement through the whitelist (memoised across rule sets and Reasoners)."""
    hit = _PARSED.get(text)
    if hit is not None:
        return hit
    statements, messages = [], []
    try:
        cast.parse_string(text, statements.append, logger=lambda _code, msg: messages.append(msg), message_limit=1)
    except RuntimeError:
        return _remember(text, ("error", _clingo_reason(messages)))
    return _remember(text, _interpret(statements))


def _precheck(stripped: str, config) -> None:
    """The checks that need no parser (RuleError): size, characters, directives, the final '.'."""
    if len(stripped) > int(config.max_rule_chars):
        raise RuleError(f"rule is {len(stripped)} characters, over the cap of {int(config.max_rule_chars)}")
    if not stripped:
        raise RuleError("empty rule")
    if stripped.startswith("#"):
        d = _DIRECTIVE.match(stripped)
        word = d.group(0) if d else "#"
        raise RuleError(_DIRECTIVE_REASONS.get(word, f"directive {word} is not allowed"))
    bad = _NOT_PRINTABLE_ASCII.search(stripped)
    if bad:
        raise RuleError(f"unexpected character {bad.group(0)!r} at position {bad.start() + 1}: rules are ASCII text")
    if not stripped.endswith((".", "]")):
        raise RuleError("rule does not end with '.'")


def parse_rule(text: str, config) -> tuple[str, str, str, str, str]:
    """(action, speed, claimed type, effective type, compiled body) of one statement, or RuleError."""
    stripped = text.strip()
    _precheck(stripped, config)
    parsed = _parse_statement(stripped)
    if parsed[0] == "error":
        raise RuleError(parsed[1])
    _, hname, hargs, lits = parsed
    if hname != "suggestion" or len(hargs) != 3:
        raise RuleError(f"head must be suggestion(Action, Speed, Type), not {hname}/{len(hargs)}")
    for (k, v), table, what in zip(hargs, (vocab.ACTIONS, vocab.SPEEDS, vocab.RULE_TYPES), ("action", "speed", "type")):
        if k != "id":
            raise RuleError(f"the head's {what} must be a constant, got {v!r}")
        if v not in table:
            raise RuleError(f"unknown {what} {v!r} in the head (allowed: {', '.join(table)})")
    action, speed, claimed = (v for _, v in hargs)
    if action == "emergency_stop" and speed != "zero":
        raise RuleError(f"emergency_stop must have speed zero, not {speed}")
    if len(lits) > int(config.max_body_literals):
        raise RuleError(f"{len(lits)} body literals, over the cap of {int(config.max_body_literals)}")
    body = _compile_body(list(lits), _arg_domains(config), config)
    tier = claimed
    if claimed in ("emergency", "safety", "legal") and not is_cautious(action, speed, claimed):
        tier = "efficiency"
    return action, speed, claimed, tier, body


def _expr_vars(node, acc):
    if node[0] == "var":
        acc.add(node[1])
    elif node[0] == "bin":
        _expr_vars(node[2], acc)
        _expr_vars(node[3], acc)
    elif node[0] == "neg":
        _expr_vars(node[1], acc)
    return acc


def _render_expr(node, ren) -> str:
    if node[0] == "num":
        return str(node[1])
    if node[0] == "var":
        return ren(node[1])
    if node[0] == "id":
        return node[1]
    if node[0] == "neg":
        return f"-({_render_expr(node[1], ren)})"
    return f"({_render_expr(node[2], ren)}{node[1]}{_render_expr(node[3], ren)})"


def _domain_size(dom) -> int:
    if isinstance(dom, set):
        return len(dom)
    if isinstance(dom, tuple) and len(dom) == 2 and isinstance(dom[1], set):
        return dom[0][1] - dom[0][0] + 1 + len(dom[1])
    return dom[1] - dom[0] + 1


def _check_const(kind: str, value, dom, pred: str) -> None:
    if isinstance(dom, tuple) and len(dom) == 2 and isinstance(dom[1], set):
        ok = (isinstance(value, int) and dom[0][0] <= value <= dom[0][1]) or value in dom[1]
    elif isinstance(dom, set):
        ok = value in dom
    else:
        ok = isinstance(value, int) and dom[0] <= value <= dom[1]
    if not ok:
        raise RuleError(f"{pred}: {value!r} is not a valid {kind}")


def is_cautious(action: str, speed: str, tier: str) -> bool:
    if tier == "emergency":
        return action in ("emergency_stop", "yield") and speed == "zero"
    return speed in CAUTIOUS_SPEEDS and action not in LANE_CHANGES



def _singletons_to_anonymous(lits):
    """A variable that occurs once in a body constrains nothing: treat it as '_' (smaller grounding)."""
    count: dict[str, int] = {}
    for lit in lits:
        if lit[0] == "atom":
            for k, v in lit[3]:
                if k == "var" and v != "_":
                    count[v] = count.get(v, 0) + 1
        else:
            for v in _expr_vars(lit[2], set()) | _expr_vars(lit[3], set()):
                count[v] = count.get(v, 0) + 1
    out = []
    for lit in lits:
        if lit[0] == "atom" and not lit[1]:
            args = [("var", "_") if k == "var" and count.get(v) == 1 else (k, v) for k, v in lit[3]]
            lit = ("atom", False, lit[2], args)
        out.append(lit)
    return out


def _narrow(lits, var_size) -> None:
    """`V < c`, `V <= c`, `V = c` bound a variable's range: use it in the ground-size estimate."""
    for lit in lits:
        if lit[0] != "cmp":
            continue
        _, op, left, right = lit
        if left[0] == "var" and right[0] == "num" and left[1] in var_size:
            limit = {"<": right[1], "<=": right[1] + 1, "=": 1}.get(op)
            if limit is not None:
                var_size[left[1]] = max(1, min(var_size[left[1]], limit))


def _compile_body(lits, dom, config) -> str:
    ren = lambda name: "U" + name  # user variables can never equal the axioms' or the engine's names
    lits = _singletons_to_anonymous(lits)
    bound, positive_vars, parts = set(), {}, []
    n_objects, fresh = 0, 0
    var_size: dict[str, int] = {}

    def note(var, kind):
        size = _domain_size(dom[kind])
        var_size[var] = min(var_size.get(var, size), size)

    # positive atoms first: they bind variables
    for lit in lits:
        if lit[0] != "atom":
            continue
        _, neg, name, args = lit
        sig = (name, len(args))
        if sig not in _SIGNATURES:
            known = ", ".join(f"{n}/{a}" for n, a in sorted(_SIGNATURES))
            raise RuleError(f"unknown predicate {name}/{len(args)} in the body (known: {known})")
        kinds = _SIGNATURES[sig]
        for (k, v), kind in zip(args, kinds):
            if k in ("num", "id"):
                _check_const(kind, v, dom[kind], name)
            elif neg and v != "_" and v not in bound:
                pass  # checked below once every positive literal has bound its variables
        if name == "object":
            if neg:
                raise RuleError("a negated object/8 literal is not allowed: negate in_path/1, lead/1, ... instead")
            n_objects += 1
            idk, idv = args[0]
            if idk == "var" and idv == "_":
                fresh += 1
                id_term = f"W{fresh}"
            else:
                id_term = ren(idv) if idk == "var" else str(idv)
                if idk == "var":
                    note(idv, "id")
            pieces = []
            for j in range(1, 8):
                k, v = args[j]
                if k == "var" and v == "_":
                    continue
                term = ren(v) if k == "var" else str(v)
                if k == "var":
                    note(v, kinds[j])
                pieces.append(f"{_OBJECT_FIELDS[j]}({id_term},{term})")
            if not pieces:
                pieces.append(f"o_cat({id_term},_)")
            parts.extend(pieces)
            if idk == "var":
                bound.add(idv)
            for k, v in args[1:]:
                if k == "var" and v != "_":
                    bound.add(v)
        elif not neg:
            terms = []
            for (k, v), kind in zip(args, kinds):
                terms.append("_" if v == "_" else ren(v) if k == "var" else str(v))
                if k == "var" and v != "_":
                    bound.add(v)
                    note(v, kind)
            parts.append(f"{name}({','.join(terms)})" if terms else name)
    if n_objects > int(config.max_object_literals):
        raise RuleError(f"{n_objects} object/8 literals, over the cap of {int(config.max_object_literals)}")
    # comparisons (an '=' with a lone unbound variable binds it), then negative atoms
    pending = [lit for lit in lits if lit[0] == "cmp"]
    progress = True
    while pending and progress:
        progress = False
        for lit in list(pending):
            _, op, left, right = lit
            lv, rv = _expr_vars(left, set()), _expr_vars(right, set())
            if (lv | rv) <= bound:
                pending.remove(lit)
                parts.append(f"{_render_expr(left, ren)}{op}{_render_expr(right, ren)}")
                progress = True
            elif op == "=" and left[0] == "var" and left[1] not in bound and rv <= bound:
                pending.remove(lit)
                bound.add(left[1])
                var_size[left[1]] = 1
                parts.append(f"{ren(left[1])}={_render_expr(right, ren)}")
                progress = True
    if pending:
        unsafe = sorted((_expr_vars(pending[0][2], set()) | _expr_vars(pending[0][3], set())) - bound)
        raise RuleError(f"unsafe variable {unsafe[0]}: it appears in no positive body literal")
    for lit in lits:
        if lit[0] == "atom" and lit[1]:
            _, _, name, args = lit
            terms = []
            for k, v in args:
                if k == "var" and v != "_" and v not in bound:
                    raise RuleError(f"unsafe variable {v} in 'not {name}(...)': bind it in a positive literal")
                terms.append("_" if v == "_" else ren(v) if k == "var" else str(v))
            parts.append(f"not {name}({','.join(terms)})" if terms else f"not {name}")
    _narrow(lits, var_size)
    estimate = 1
    for var, size in var_size.items():
        estimate *= size
    estimate *= int(config.max_objects) ** fresh
    if estimate > int(config.max_ground_estimate):
        raise RuleError(f"about {estimate} ground instances, over the cap of {int(config.max_ground_estimate)}: "
                        "use fewer free variables or fewer object literals")
    return ", ".join(parts)


def _cap(config, key: str, default: int) -> int:
    return int(config.get(key, default)) if hasattr(config, "get") else int(getattr(config, key, default))


def validate_rules(rules, config, *, source: str = "rules", start: int = 1) -> Validation:
    """Validates rule texts (a string with many statements, or a list of them).

    Never raises on bad rules: each bad statement lands in `rejected` with its reason.
    Bounded work: texts over `max_rule_text_chars` in all are refused whole, and past
    `max_statements` statements the rest are summarised in one rejection, unread.
    """
    texts = [rules] if isinstance(rules, str) else list(rules or [])
    text_cap, statement_cap = _cap(config, "max_rule_text_chars", 100_000), _cap(config, "max_statements", 64)
    total = sum(len(t) for t in texts if isinstance(t, str))
    if total > text_cap:
        reason = f"{total} characters of rules, over the cap of {text_cap} (reasoning.max_rule_text_chars)"
        return Validation(rules=[], rejected=[{"rule": f"<{len(texts)} text(s), {total} characters>", "reason": reason}],
                          demoted=[])
    statements = []
    for t in texts:
        if not isinstance(t, str):
            statements.append((repr(t)[:80], "a rule must be a string"))
            continue
        statements += _scan(t)
    accepted, rejected, demoted, seen = [], [], [], set()
    for i, (text, early) in enumerate(statements):
        if i >= statement_cap:
            rejected.append({"rule": text[:80], "reason": f"and {len(statements) - i} more statements, not examined: "
                             f"over the cap of {statement_cap} statements per frame (reasoning.max_statements)"})
            break
        if early:
            rejected.append({"rule": text, "reason": early})
            continue
        if len(accepted) >= int(config.max_rules):
            rejected.append({"rule": text, "reason": f"over the cap of {int(config.max_rules)} rules per frame"})
            continue
        try:
            action, speed, claimed, tier, body = parse_rule(text, config)
        except RuleError as e:
            rejected.append({"rule": text, "reason": str(e)})
            continue
        key = (action, speed, tier, body)
        if key in seen:
            rejected.append({"rule": text, "reason": "duplicate of an accepted rule"})
            continue
        seen.add(key)
        rule = Rule(text=text, rule_id=f"r{start + len(accepted)}", action=action, speed=speed, tier=tier,
                    claimed=claimed, body=body, source=source)
        accepted.append(rule)
        if tier != claimed:
            demoted.append({"rule": text, "claimed": claimed, "type": tier,
                            "reason": f"a rule typed {claimed} must be cautious; {action} at {speed} is not"})
    return Validation(rules=accepted, rejected=rejected, demoted=demoted)
