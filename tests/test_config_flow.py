"""tools/config_flow.py counts a config's flow right: on a toy two-module package written in tmp_path."""

from __future__ import annotations

import importlib
import importlib.util
import sys
import textwrap

import pytest

from tools.config_flow import FlowTracer, fresh

A = """
from dataclasses import dataclass, field
from pathlib import Path

from toyflow import b


@dataclass
class Sub:
    name: str = "alpha"
    scale: float = 2.5


@dataclass
class Cfg:
    root: Path = Path("/tmp/toyflow-root")
    sub: Sub = field(default_factory=Sub)
    count: int = 3


@dataclass
class Job:
    label: str


def helper(n):
    return n


def run(cfg):
    total = b.use(cfg.sub.name, factor=cfg.sub.scale)  # a -> b, two names
    b.use("alpha", factor=1.5)  # the literal equal to the config's string: not the config's value
    b.many([cfg.root])  # one level inside a list: counted
    b.nested([[cfg.root]])  # two levels inside: not looked at
    helper(cfg.count)  # a small int: CPython shares it, skipped
    b.take(Job(cfg.sub.name))  # built from the config: followed
    return total
"""

B = """
def use(label, factor):
    return len(label) * factor


def many(paths):
    return back(paths[0])


def back(p):
    return p


def nested(rows):
    return rows


def take(job):
    return job.label
"""


@pytest.fixture
def toyflow(tmp_path):
    pkg = tmp_path / "toyflow"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text(textwrap.dedent(A))
    (pkg / "b.py").write_text(textwrap.dedent(B))
    spec = importlib.util.spec_from_file_location("toyflow", pkg / "__init__.py", submodule_search_locations=[str(pkg)])
    sys.modules["toyflow"] = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(sys.modules["toyflow"])
    try:
        yield importlib.import_module("toyflow.a")
    finally:
        for name in [n for n in sys.modules if n == "toyflow" or n.startswith("toyflow.")]:
            del sys.modules[name]


def test_the_tracer_counts_modules_returns_and_names(toyflow):
    cfg = fresh(toyflow.Cfg())
    assert cfg == toyflow.Cfg() and cfg.sub.name is not toyflow.Sub().name  # equal, but not the code's constant
    tracer = FlowTracer("toyflow")
    tracer.track(cfg)
    assert tracer.run(lambda: toyflow.run(cfg)) == 12.5
    s = tracer.summary()
    assert list(s["modules"]) == ["toyflow.a", "toyflow.b"]
    # a -> b carrying the config: use (line of the config's values only), many, take; not nested, not the literal
    assert sorted((r["to"], r["names"]) for r in s["returns"]) == [
        ("toyflow.b.many", ["paths"]),
        ("toyflow.b.take", ["job"]),
        ("toyflow.b.use", ["factor", "label"]),
    ]
    assert s["counts"]["modules"] == 2 and s["counts"]["returns"] == 3
    assert s["names"] == ["cfg", "factor", "job", "label", "p", "paths"]  # back(p) inside b counts a name, no return
    assert "toyflow.a.helper:n" not in s["function_names"] and "cfg.count" in tracer.skipped
    assert s["counts"]["returns_earlier"] == 0  # b never hands the values back to a


def test_a_call_back_into_the_first_module_is_a_return_to_an_earlier_one(toyflow, tmp_path):
    (tmp_path / "toyflow" / "c.py").write_text("def call(f, x):\n    return f(x)\n")
    c = importlib.import_module("toyflow.c")
    cfg = fresh(toyflow.Cfg())
    tracer = FlowTracer("toyflow")
    tracer.track(cfg)
    tracer.run(lambda: toyflow.run(cfg) + c.call(toyflow.helper, cfg.sub.scale))
    s = tracer.summary()
    # c received the scale and handed it to a.helper: a had it first, c does not import a
    assert [(r["from"].split(":")[0], r["to"]) for r in s["returns_earlier"]] == [
        ("toyflow.c.call", "toyflow.a.helper")
    ]
    assert s["counts"]["modules"] == 3 and s["counts"]["returns"] == 3


def test_data_flows_one_way_the_protocol_never_imports_the_report():
    """prior -> alignment -> masks -> protocol -> report: the protocol writes records, the report reads them (a
    call from the protocol into report would put report on the config's path, docs/results/config_flow.json)."""
    import ast
    from pathlib import Path

    import reliable_depth.protocol

    found = []
    for path in sorted(Path(reliable_depth.protocol.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
            found += [f"{path.name}:{node.lineno} {n}" for n in names if n.startswith("reliable_depth.report")]
    assert not found, found
