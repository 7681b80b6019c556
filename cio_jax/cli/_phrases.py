"""The options a library text names besides its field, as each command prints them.

A library message or note that names another option than its error's field names it as
the library's keyword argument would (``use loss='mse'``, ``events='truth'``,
``not with force_only``); the command whose flag sets that option prints the flag
(``use --loss mse``).  ``PHRASES``: {command: ((pattern, replacement), ...)}, regular
expressions; ``"*"`` applies to every command.  ``flags_in`` serves the error lines
(``_fields.error_text``) and the results a command prints or stores (``flags_in_doc``).
"""

from __future__ import annotations

import re

_EVENTS = (r"\bevents='(\w+)'", r"--events \1")

PHRASES: dict[str, tuple[tuple[str, str], ...]] = {
    "*": ((r"\(e\.g\. vehicle=FILE\)", "(e.g. --vehicle FILE)"), _EVENTS,
          (r"\bfor estimator='(\w+)', got\b", r"for --estimator \1, got"),
          (r"\buse it with estimator='(\w+)'\)", r"use it with --estimator \1)"),
          (r"\bof one rate \(episodes=SEL\)", "of one rate (--episodes)")),
    "detect": ((r"\bterms='([^']*)'", r"--terms \1"), (r"^options\.threshold$", "--threshold"),
               (r"\bleft out \(not in terms\)", "left out (--terms)"),
               (r"\bexpected less than the threshold = ", "expected less than --threshold = ")),
    "evaluate": ((r"\bto estimator='(\w+)' only\b", r"to --estimator \1 only"),),
    "tune": ((r"\buse loss='(\w+)'", r"use --loss \1"),),
    "noise": ((r"\bthe static segment\b", "the --static segment"),),
    "import": ((r"\boverride with rate_hz\b", "override with --rate"),
               (r"\bfrom the mapping / rate_hz\b", "from the mapping / --rate")),
    "sweep": ((r"\bpass resume=True\b", "pass --resume"),),
    "sysid": ((r"\bnot with force_only$", "not with --force-only"),
              (r"\(or fit_cq=False\)", "(or fit_cq=False / --no-cq)"),
              (r"\brotor_gate=False\b", "--no-rotor-gate"), (r"\bvelocity='(\w+)'", r"--velocity \1"),
              (r"\bbody='(\w+)'", r"--body \1"), (r"\bthrust_axis='(\w+)'", r"--thrust-axis \1")),
    "navigate": ((r"\bapplies to filter='ins' only$", "applies to --filter ins only"),),
}


def flags_in(text: str, command: str) -> str:
    """A library text with the options it names written as ``command``'s flags.

    Args:
        text: a library message or note.
        command: the subcommand that prints or stores it.

    Returns:
        The text as the command prints it.
    """
    for pattern, shown in PHRASES.get(command, ()) + PHRASES["*"]:
        text = re.sub(pattern, shown, text)
    return text


def flags_in_doc(doc, command: str):
    """``flags_in`` on every string of a result (dicts, lists, tuples; other values kept).

    Args:
        doc: the result (a JSON-like value).
        command: the subcommand that prints or stores it.

    Returns:
        A copy with the strings rewritten (dict keys kept).
    """
    if isinstance(doc, str):
        return flags_in(doc, command)
    if isinstance(doc, dict):
        return {k: flags_in_doc(v, command) for k, v in doc.items()}
    if type(doc) in (list, tuple):
        return type(doc)(flags_in_doc(v, command) for v in doc)
    return doc
