"""Every path the dashboard calls (web/js/endpoints.js, parsed here) exists in the real services' OpenAPI
with the method the pages use, and no page spells a backend path of its own outside endpoints.js.

endpoints.js states each entry's methods at the start of its comment ("// GET list, POST {...}") and
the values of a parameter with a fixed set ("a: pause|resume|abort"); this test holds it to that."""

from __future__ import annotations

import itertools
import re

import pytest

from tests.conftest import REPO
from tests.web import real_apis

JS = REPO / "web" / "js"
GROUPS = {"RIG": "rig", "JOBS": "jobs", "RENDER": "render", "DOME": "dome", "GATEWAY": "gateway"}
ENTRY = re.compile(r"""^\s*(?P<key>\w+):\s*(?:"(?P<lit>[^"]*)"|\((?P<args>[^)]*)\)\s*=>\s*`(?P<tpl>[^`]*)`)\s*,"""
                   r"""\s*(?://\s*(?P<comment>.*))?$""")
SAMPLE = {"id": "x-1", "i": "0"}  # what a parameter without a fixed set stands for


def endpoints() -> list[tuple[str, str, str, list[str], set[str]]]:
    """(group, key, path template as written, concrete paths, methods) for every entry."""
    text = (JS / "endpoints.js").read_text()
    out = []
    for group in GROUPS:
        block = re.search(rf"export const {group} = \{{\n(.*?)\n\}};", text, re.S)
        assert block, f"endpoints.js has no {group}"
        for line in block.group(1).splitlines():
            if not line.strip() or line.strip().startswith("//"):
                continue
            m = ENTRY.match(line)
            assert m, f"endpoints.js: cannot read this entry of {group}: {line.strip()}"
            comment = m.group("comment") or ""
            methods = set(re.findall(r"\b(GET|POST|PUT|PATCH|DELETE)\b", comment.split(";")[0].split(":")[0]))
            assert methods, f"{group}.{m.group('key')}: its comment must start with the method(s): {line.strip()}"
            if m.group("lit") is not None:
                out.append((group, m.group("key"), m.group("lit"), [m.group("lit")], methods))
                continue
            args = [a.strip() for a in m.group("args").split(",") if a.strip()]
            choices = {}
            for a in args:
                fixed = re.search(rf"\b{a}:\s*([\w-]+(?:\|[\w-]+)+)", comment)
                choices[a] = fixed.group(1).split("|") if fixed else [SAMPLE.get(a, "x")]
            paths = []
            for combo in itertools.product(*(choices[a] for a in args)):
                values = dict(zip(args, combo, strict=True))
                paths.append(re.sub(r"\$\{(?:encodeURIComponent\()?(\w+)\)?\}", lambda g, v=values: v[g.group(1)],
                                    m.group("tpl")))
            out.append((group, m.group("key"), m.group("tpl"), paths, methods))
    return out


ENDPOINTS = endpoints()


def test_endpoints_js_is_read_whole():
    keys = {(g, k) for g, k, *_ in ENDPOINTS}
    for must in [("RIG", "jog"), ("RIG", "sessionAction"), ("JOBS", "action"), ("RENDER", "renders"),
                 ("DOME", "truth"), ("RENDER", "quality")]:
        assert must in keys


@pytest.mark.parametrize("group,key,template,paths,methods", ENDPOINTS,
                         ids=[f"{g}.{k}" for g, k, *_ in ENDPOINTS])
def test_dashboard_path_exists_in_the_real_service(group, key, template, paths, methods):
    service = GROUPS[group]
    for path in paths:
        hit = real_apis.match(service, path)
        assert hit, f"{group}.{key} = {path}: the {service} service has no such path"
        missing = methods - hit[1]
        assert not missing, f"{group}.{key} = {path} ({hit[0]}): {service} does not answer {sorted(missing)}"


def test_pages_spell_no_backend_path_of_their_own():
    """Paths live in endpoints.js only, so the test above sees every one the pages call."""
    literal = re.compile(r"""["'`](/api/|/v1/|/healthz)""")
    for f in sorted(JS.rglob("*.js")):
        if f.name == "endpoints.js":
            continue
        for n, line in enumerate(f.read_text().splitlines(), 1):
            code = line.split("//")[0] if not line.lstrip().startswith("*") else ""
            assert not literal.search(code), f"{f.relative_to(REPO)}:{n} spells a path: {line.strip()}"
