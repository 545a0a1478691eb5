"""From whitelisted statements to the engine's rules: signatures, domains, safety, caps, tiers.

`validate_rules` runs the pipeline over rule texts: `scan` splits them,
`whitelist` parses each statement and refuses any node off the whitelist,
and this module checks what remains against the facts the engine states and
compiles it:
  * each body atom is a fact predicate of `facts.FACT_PREDICATES` with the
    right arity, its constants within each argument's domain (negated
    `object/8` is not allowed), and the head's action, speed and type are of
    `nsjax.vocab`;
  * every variable is bound by a positive literal (safety);
  * caps bound the work a rule can cause: text size, statements examined,
    rule count, characters per rule, body literals, object literals and the
    estimated ground size (see `reasoning/config.py` and docs/guarantees.md).
A rejected rule is quarantined (reported), never fatal.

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

from nsjax import vocab
from nsjax.reasoning import facts as F
from nsjax.reasoning.validate.scan import scan
from nsjax.reasoning.validate.whitelist import RuleError, parse_statement, precheck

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
    ("occluding", 1): ("id",),
    ("passable", 2): ("id", "side"),
    ("evadable", 2): ("id", "side"),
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


def parse_rule(text: str, config) -> tuple[str, str, str, str, str]:
    """(action, speed, claimed type, effective type, compiled body) of one statement, or RuleError."""
    stripped = text.strip()
    precheck(stripped, config)
    parsed = parse_statement(stripped)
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
    bound, parts = set(), []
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
    for size in var_size.values():
        estimate *= size
    estimate *= int(config.max_objects) ** fresh
    if estimate > int(config.max_ground_estimate):
        raise RuleError(
            f"about {estimate} ground instances, over the cap of {int(config.max_ground_estimate)}: "
            "use fewer free variables or fewer object literals"
        )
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
        return Validation(
            rules=[], rejected=[{"rule": f"<{len(texts)} text(s), {total} characters>", "reason": reason}], demoted=[]
        )
    statements = []
    for t in texts:
        if not isinstance(t, str):
            statements.append((repr(t)[:80], "a rule must be a string"))
            continue
        statements += scan(t)
    accepted, rejected, demoted, seen = [], [], [], set()
    for i, (text, early) in enumerate(statements):
        if i >= statement_cap:
            rejected.append(
                {
                    "rule": text[:80],
                    "reason": f"and {len(statements) - i} more statements, not examined: "
                    f"over the cap of {statement_cap} statements per frame (reasoning.max_statements)",
                }
            )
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
        rule = Rule(
            text=text,
            rule_id=f"r{start + len(accepted)}",
            action=action,
            speed=speed,
            tier=tier,
            claimed=claimed,
            body=body,
            source=source,
        )
        accepted.append(rule)
        if tier != claimed:
            demoted.append(
                {
                    "rule": text,
                    "claimed": claimed,
                    "type": tier,
                    "reason": f"a rule typed {claimed} must be cautious; {action} at {speed} is not",
                }
            )
    return Validation(rules=accepted, rejected=rejected, demoted=demoted)
