"""The whitelist: one statement through Clingo's own parser, accepted only if every node is allowed.

Each statement is parsed by `clingo.ast` (the grammar Clingo itself uses, so
nothing accepted here can fail to parse later) and accepted only if every
node of its syntax tree is on a whitelist: a head `suggestion(A, S, T)` (or
the bare fact), body literals `p(t1, ..., tn)` / `not p(...)` with simple
terms (variables, `_`, integers, constants), and comparisons `E1 op E2`, op
in < <= > >= = !=, E an arithmetic expression over variables, integers and
constants with + - * and unary -. Everything else is refused with a reason:
directives (`#script`, which would run code inside Clingo, `#include`,
`#external`, `#const`, `#show`, `#minimize`, ...), weak constraints,
integrity constraints, choice rules, aggregates, conditional literals,
disjunction, pools, intervals, function terms, strings, other heads, and
anything Clingo cannot parse (with Clingo's message).

Checks that need no parser come first (`precheck`): the size cap, the
characters (printable ASCII only) and directives. The result is a small
tuple form of the statement (`parse_statement`) that `compile` checks
against the fact predicates and renders; it depends on the text alone, so
it is memoised across rule sets and Reasoners.
"""

from __future__ import annotations

import re

import clingo
from clingo import ast as cast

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


class RuleError(ValueError):
    """Why one rule was rejected (caught and recorded, never fatal)."""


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
_AGGREGATE_NAMES = {
    cast.AggregateFunction.Count: "#count",
    cast.AggregateFunction.Sum: "#sum",
    cast.AggregateFunction.SumPlus: "#sum+",
    cast.AggregateFunction.Min: "#min",
    cast.AggregateFunction.Max: "#max",
}
_COMPARISONS = {
    cast.ComparisonOperator.LessThan: "<",
    cast.ComparisonOperator.LessEqual: "<=",
    cast.ComparisonOperator.GreaterThan: ">",
    cast.ComparisonOperator.GreaterEqual: ">=",
    cast.ComparisonOperator.Equal: "=",
    cast.ComparisonOperator.NotEqual: "!=",
}
_ARITHMETIC = {cast.BinaryOperator.Plus: "+", cast.BinaryOperator.Minus: "-", cast.BinaryOperator.Multiplication: "*"}


def _type(node) -> str:
    return node.ast_type.name


def _clingo_reason(messages: list[str]) -> str:
    """Clingo's first parser message without its '<string>:' prefix."""
    if not messages:
        return "Clingo cannot parse it"
    first = messages[0].strip().splitlines()[0]
    m = _CLINGO_MESSAGE.match(first)
    where = f" (column {m.group(2)})" if m else ""
    return f"Clingo cannot parse it: {first[m.end() :] if m else first}{where}"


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
    if (
        kind == "UnaryOperation"
        and t.operator_type == cast.UnaryOperator.Minus
        and _type(t.argument) == "SymbolicTerm"
        and t.argument.symbol.type == clingo.SymbolType.Number
    ):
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
        raise RuleError(
            "integrity constraints (rules without a head) are not allowed: they can make a frame unsatisfiable"
        )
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


def parse_statement(text: str) -> tuple:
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


def precheck(stripped: str, config) -> None:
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
