"""Rule validation before anything reaches the engine: Clingo's own parser and a whitelist visitor.

Extracted and user rules are untrusted text. They pass three stages, each a
module of this package:
  * `scan`: the text is split into statements in one linear pass
    (comments removed, `#script` blocks kept whole), so each statement is
    judged on its own;
  * `whitelist`: each statement is parsed by `clingo.ast` and accepted only
    if every node of its syntax tree is allowed (a `suggestion/3` head, fact
    literals, comparisons over + - *); directives, aggregates, choice rules,
    pools, strings and the rest are refused with a reason;
  * `compile`: the accepted form is checked against the fact predicates and
    their argument domains, for safety and against the caps, a claimed
    emergency / safety / legal type is kept only for cautious suggestions,
    and the body is rendered over the engine's internal predicates with
    renamed variables.
A rejected rule is quarantined (reported), never fatal. `validate_rules` is
the entry point; docs/guarantees.md states what it guarantees.
"""

from nsjax.reasoning.validate.compile import (
    _SIGNATURES,  # noqa: F401
    CAUTIOUS_SPEEDS,
    LANE_CHANGES,
    Rule,
    Validation,
    is_cautious,
    parse_rule,
    validate_rules,
)
from nsjax.reasoning.validate.scan import split_statements
from nsjax.reasoning.validate.whitelist import _PARSED, RuleError  # noqa: F401

# _PARSED (the parse memo a benchmark clears) and _SIGNATURES (checked against the fact predicates by a test)
# are the same objects as in their modules.
__all__ = [
    "CAUTIOUS_SPEEDS",
    "LANE_CHANGES",
    "Rule",
    "RuleError",
    "Validation",
    "is_cautious",
    "parse_rule",
    "split_statements",
    "validate_rules",
]
