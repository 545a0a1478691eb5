"""Splitting an ASP rule text into statements, before any parser sees it.

Rules arrive as one text (or a list of texts) with many statements; each
statement is validated on its own, so that one bad rule is rejected alone
and the others still count. The split must agree with Clingo's own reading:
a '.' inside a string, `..` (an interval) or a comment ends nothing, a
`#script ... #end.` block stays whole (so it is refused as one statement
instead of leaking its Python lines), and the weights `[w@p]` after a weak
constraint's '.' belong to it. An unterminated `%*` block comment ends the
scan with a rejection, since Clingo would swallow the rest of the text.

One left-to-right pass: every search resumes where the last one stopped, so
the time is linear in the text, also for adversarial input (a regex that
rescans the rest of the text per comment took 30 s on 120 KB of `%* `).
"""

from __future__ import annotations

import re

# Where the statement scanner stops to look: strings, comments, statement ends, script blocks.
_SPECIAL = re.compile(r'"|%\*|%|\.\.|\.|#script\b')
_STRING_END = re.compile(r'(?:[^"\\\n]|\\.)*"')
_SCRIPT_END = re.compile(r"#end\s*\.")
_WEIGHTS = re.compile(r"\s*\[")


def scan(text: str) -> list[tuple[str, str | None]]:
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
        buf.append(text[pos : m.start()])
        if tok == '"':
            e = _STRING_END.match(text, m.end())
            end = e.end() if e else n if (nl := text.find("\n", m.end())) < 0 else nl  # unterminated: Clingo says so
            buf.append(text[m.start() : end])
            pos = end
        elif tok == "%*":
            close = text.find("*%", m.end())
            if close < 0:
                flush()
                line = text.count("\n", 0, m.start()) + 1
                out.append(
                    (text[m.start() : m.start() + 40], f"unterminated block comment: '%*' on line {line} has no '*%'")
                )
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
            out.append((text[m.start() : end].strip(), None))
            pos = end
        else:  # '.': the end of a statement (weak-constraint / heuristic weights belong to it)
            end = m.end()
            w = _WEIGHTS.match(text, end)
            if w:
                close = text.find("]", w.end())
                end = n if close < 0 else close + 1
            buf.append(text[m.start() : end])
            flush()
            pos = end
    flush()
    return out


def split_statements(text: str) -> list[str]:
    """Statements of an ASP text, comments removed; #script blocks kept whole."""
    return [s for s, _ in scan(text)]
