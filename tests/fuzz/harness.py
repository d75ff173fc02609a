"""Schemathesis against one in-process app: every operation, a few positive and negative examples each.

Failures are collected, not raised, so one run lists every finding instead of shrinking the first one.
"""

from __future__ import annotations

import os
import time
from collections import Counter
from dataclasses import dataclass, field

import hypothesis
import hypothesis.strategies as st
import schemathesis
from schemathesis import GenerationMode
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

CHECKS = [status_code_conformance, content_type_conformance, response_schema_conformance]
# A backend that cannot be reached, a queue that is full, an upstream that did not answer in time are
# honest answers where documented (status_code_conformance checks that); anything else 5xx is a bug.
SERVER_ERRORS_ALLOWED = {502, 503, 504}
# LIGHTDOME_FUZZ_EXPLORE=1: fresh random examples each run (to look for more; CI runs the fixed ones)
EXPLORE = os.environ.get("LIGHTDOME_FUZZ_EXPLORE") == "1"


@dataclass
class Findings:
    failures: dict[tuple[str, str], str] = field(default_factory=dict)  # (operation, what) -> one example
    calls: int = 0
    seconds: dict[str, float] = field(default_factory=dict)  # operation -> time spent on it
    statuses: Counter = field(default_factory=Counter)  # status code -> answers

    def add(self, operation: str, what: str, example: str) -> None:
        self.failures.setdefault((operation, what), example)

    def report(self) -> str:
        return "\n".join(f"{op}: {what}\n    {ex}" for (op, what), ex in sorted(self.failures.items()))


def _strategy(operation, known: dict[str, list[str]], body=None):
    modes = [operation.as_strategy(generation_mode=m) for m in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)]
    names = {p.name for p in operation.path_parameters}
    fixed = {k: v for k, v in known.items() if k in names}
    if fixed:  # real names too, so the fuzzer gets past 404 to the route's work
        for values in zip(*fixed.values(), strict=False):
            params = dict(zip(fixed, values, strict=True))
            modes.append(operation.as_strategy(path_parameters=params))
            if body is not None:  # and bodies that pass validation, to reach the work itself
                modes.append(body.flatmap(lambda b, p=params: operation.as_strategy(path_parameters=p, body=b)))
    return st.one_of(modes)


def _example(case) -> str:
    try:
        return case.as_curl_command()[:600]
    except Exception:  # noqa: BLE001 - only a description
        return repr(case)[:600]


def fuzz(app, *, headers: dict[str, str], max_examples: int, known: dict[str, list[str]] | None = None,
         skip: frozenset[str] = frozenset(), bodies: dict | None = None) -> Findings:
    """Fuzz every operation of ``app`` (except ``skip``, as ``"GET /path"``) and return the findings.
    ``known``: real values of path parameters; ``bodies``: ``"POST /path"`` -> a strategy of valid bodies."""
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    found = Findings()
    for result in schema.get_all_operations():
        operation = result.ok()
        label = f"{operation.method.upper()} {operation.path}"
        if label not in skip:
            t0 = time.perf_counter()
            _fuzz_operation(operation, label, found, headers, max_examples, known or {}, (bodies or {}).get(label))
            found.seconds[label] = time.perf_counter() - t0
    return found


def _fuzz_operation(operation, label: str, found: Findings, headers: dict, max_examples: int,
                    known: dict, body) -> None:
    @hypothesis.settings(max_examples=max_examples, deadline=None, database=None, derandomize=not EXPLORE,
                         phases=[hypothesis.Phase.explicit, hypothesis.Phase.generate],
                         suppress_health_check=list(hypothesis.HealthCheck))
    @hypothesis.given(case=_strategy(operation, known, body))
    def run(case):
        found.calls += 1
        try:
            response = case.call(headers=headers)
        except Exception as exc:  # noqa: BLE001 - the app raised: in a server, a 500
            found.add(label, f"500: {type(exc).__name__}: {str(exc)[:200]}", _example(case))
            return
        code = response.status_code
        found.statuses[code] += 1
        if code >= 500 and code not in SERVER_ERRORS_ALLOWED:
            found.add(label, f"{code}: {response.text[:200]}", _example(case))
            return
        try:
            case.validate_response(response, checks=CHECKS, headers=headers)
        except (AssertionError, BaseExceptionGroup) as exc:  # one check failure, or a group of them
            for failure in getattr(exc, "exceptions", (exc,)):
                title = getattr(failure, "title", type(failure).__name__)
                found.add(label, f"{code} {title}", f"{str(failure).strip()[:300]}\n    {_example(case)}")

    run()
