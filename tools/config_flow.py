"""Follow the protocol's config through the calls (issue 21): which modules of the package receive its values, how
often a call carries them back into a module that had them earlier, and under which parameter names.

Run it on a tree (the `reliable_depth` that Python imports: PYTHONPATH picks the checkout):

    PYTHONPATH=/path/to/checkout python tools/config_flow.py --label main --out docs/results/config_flow.json

It prepares a tiny scene from the bundled frames in a temp folder, runs one real `run_pipeline` (6 iterations,
a checkpoint every 4, on the CPU, init lidar, lambda 0.05, the other settings at their defaults) under
`sys.setprofile`, and adds the tree's counts to the JSON file under `--label` (the other trees' entries are kept, so
several trees share one file).

What is followed (the same rule for every tree):
- Tracked values: the PipelineConfig and everything reachable from it (sub-configs, lists, tuples, dicts, keys and
  values, Paths, strings, floats, ints), by identity. Before the run every leaf is replaced by a fresh equal copy
  (strings rebuilt, floats and ints re-parsed, tuples rebuilt), so a tracked object is never also a constant of
  the code (the string "test" of the config is otherwise the same object as every literal "test").
- Skipped (they cannot be told apart from the code's own values): None, bools, ints in [-5, 256] (CPython's cached
  ints: the config's iters, save_every and seeds here), the empty string and one-character strings, the empty
  tuple. The JSON lists the skipped leaves.
- Built from them (one generation, no chains): an instance of a dataclass of the package whose __init__ receives a
  tracked value (TrainSettings filled from the config, a MaskConfig made by dataclasses.replace, a RunResult) is
  tracked too. Objects made by conversions (Path(p), str(p), dict(d)) are new objects and are not followed.
- A flow call: a call into a function of the package with a tracked value among its arguments (positional or
  keyword, including self and *args/**kwargs, or one level inside a list/tuple/set/dict argument). Its caller is
  the nearest frame of the package above it (standard-library frames between, e.g. dataclasses.replace or
  contextlib, are looked through). A generator's resumptions are not new calls.
- The protocol's flow (the headline, `protocol`): the flow calls with no third-party frame between them and the
  traced call. The calls nerfstudio makes into the package while it trains or loads a model (the model reading
  depth_lambda from its config, the datamanager) are counted only in the `all_calls` variant.

Counts (each also at `units` granularity, where a subpackage - protocol/, data/, models/ - is one module):
- modules: the package's modules that receive tracked values, in the order they first do.
- returns ("returns to lower modules"): distinct call sites (caller module, function, line -> callee function) of
  flow calls from one module into another that the caller imports (directly or through others, imports inside
  functions included): the config handed down to a lower module. Reported beside it: `crossings` (every call site
  between two modules), `returns_earlier` (into a module that received tracked values before the caller did),
  `returns_on_path` (into a module with a frame on the call path above), `returns_revisits` (into a module that
  already had tracked values when the site first carried them).
- names: the distinct parameter names under which tracked values are received; `function_names`: the distinct
  module.function:param triples; `module_names`: module:param pairs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path, PurePath
from typing import Any, Callable, Dict, List, Optional, Tuple

CO_VARARGS, CO_VARKEYWORDS = 0x04, 0x08
CO_GENERATOR_LIKE = 0x20 | 0x80 | 0x200  # generator, coroutine, async generator
CONTAINERS = (list, tuple, set, frozenset, dict)


def skipped(value: Any) -> bool:
    """Values that identity cannot follow: singletons and the objects CPython shares between unrelated code."""
    if value is None or isinstance(value, bool) or value is Ellipsis or value is NotImplemented:
        return True
    if isinstance(value, int) and -5 <= value <= 256:
        return True
    if isinstance(value, str) and len(value) < 2:
        return True
    return isinstance(value, tuple) and not value


def fresh(value: Any) -> Any:
    """An equal copy of `value` whose leaves are new objects (no constant of any code shares them)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        kw = {f.name: fresh(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
        return type(value)(**kw)
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, str):
        return "".join(list(value)) if len(value) > 1 else value
    if isinstance(value, float):
        return float(repr(value))
    if isinstance(value, int):
        return int(str(value))
    if isinstance(value, PurePath):
        return type(value)(str(value))
    if isinstance(value, dict):
        return type(value)((fresh(k), fresh(v)) for k, v in value.items())
    if isinstance(value, (list, tuple, set, frozenset)):
        return type(value)(fresh(v) for v in value)
    return value


class FlowTracer:
    """Records the flow calls of one run into the modules whose names start with `package`."""

    def __init__(self, package: str) -> None:
        self.package = package
        self.tracked: Dict[int, Tuple[Any, str]] = {}  # id -> (object, where in the config); objects kept alive
        self.derived: Dict[int, Tuple[Any, str]] = {}
        self.skipped: List[str] = []
        self.calls: List[Dict] = []  # one per dynamic flow call
        self.first: Dict[str, int] = {}  # module -> order of its first flow call
        self._starts: Dict[Any, int] = {}  # generator code -> offset of its first RESUME (where it starts)

    # -- what is tracked
    def track(self, cfg: Any, label: str = "cfg") -> None:
        self._walk(cfg, label)

    def _walk(self, value: Any, label: str) -> None:
        if skipped(value):
            self.skipped.append(label)
            return
        if id(value) in self.tracked:
            return
        self.tracked[id(value)] = (value, label)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            for f in dataclasses.fields(value):
                self._walk(getattr(value, f.name), f"{label}.{f.name}")
        elif isinstance(value, dict):
            for k, v in value.items():
                self._walk(k, f"{label}[key {k!r}]")
                self._walk(v, f"{label}[{k!r}]")
        elif isinstance(value, (list, tuple, set, frozenset)):
            for i, v in enumerate(value):
                self._walk(v, f"{label}[{i}]")

    def _label(self, value: Any) -> Optional[str]:
        hit = self.tracked.get(id(value)) or self.derived.get(id(value))
        return hit[1] if hit is not None and hit[0] is value else None

    def _hits(self, value: Any, depth: int) -> List[str]:
        """Labels of the tracked values in `value` (itself, or `depth` levels inside containers)."""
        label = self._label(value)
        if label is not None:
            return [label]
        if depth == 0 or not isinstance(value, CONTAINERS):
            return []
        items = [*value.keys(), *value.values()] if isinstance(value, dict) else list(value)
        return [h for v in items for h in self._hits(v, depth - 1)]

    # -- the profiler
    def _mine(self, frame) -> bool:
        return frame.f_globals.get("__name__", "").startswith(self.package)

    def _start(self, code) -> int:
        if code not in self._starts:
            import dis

            self._starts[code] = next(i.offset for i in dis.get_instructions(code) if i.opname == "RESUME")
        return self._starts[code]

    def _profile(self, frame, event: str, arg: Any) -> None:
        if event != "call" or not self._mine(frame):
            return
        code = frame.f_code
        if code.co_flags & CO_GENERATOR_LIKE and frame.f_lasti != self._start(code):
            return  # a generator's resumption, not a call
        names = list(code.co_varnames[: code.co_argcount + code.co_kwonlyargcount])
        n_fixed = len(names)
        if code.co_flags & CO_VARARGS:
            names.append(code.co_varnames[len(names)])
        if code.co_flags & CO_VARKEYWORDS:
            names.append(code.co_varnames[len(names)])
        local = frame.f_locals
        received = {}
        for i, name in enumerate(names):
            if name in local:
                hits = self._hits(local[name], 2 if i >= n_fixed else 1)
                if hits:
                    received[name] = hits
        if not received:
            return
        module = frame.f_globals["__name__"]
        site, path, library, pending, entry = None, [], False, False, False
        up = frame.f_back
        while up is not None:  # the package's frames above; a third-party frame between two of them is `library`
            if up.f_code is FlowTracer.run.__code__:
                entry = True  # the frames above are the driver's
                break
            if self._mine(up):
                if site is None:
                    site = (up.f_globals["__name__"], up.f_code.co_qualname, up.f_lineno)
                path.append(up.f_globals["__name__"])
                library |= pending
            elif not _stdlib(up.f_code.co_filename):
                pending = True
            up = up.f_back
        self.calls.append(
            {
                "callee": (module, code.co_qualname),
                "site": site,
                "path": path,
                "received": received,
                "library": library or not entry,  # not entry: another thread, started by a library
            }
        )
        if code.co_name == "__init__" and names and names[0] == "self":
            obj = local["self"]
            # built directly from the config: a generation-0 value among its other arguments (no chains)
            gen0 = any(not h.startswith("<") for n, hits in received.items() if n != "self" for h in hits)
            if gen0 and dataclasses.is_dataclass(obj) and id(obj) not in self.tracked:
                where = f"{type(obj).__name__}@{site[0]}:{site[2]}" if site else type(obj).__name__
                self.derived.setdefault(id(obj), (obj, f"<{where}>"))

    def run(self, fn: Callable[[], Any]) -> Any:
        sys.setprofile(self._profile)
        threading.setprofile(self._profile)
        try:
            return fn()
        finally:
            sys.setprofile(None)
            threading.setprofile(None)

    # -- the counts
    def summary(self, protocol_only: bool = True, units: bool = False) -> Dict:
        """The counts over the flow calls (`protocol_only`: those with no third-party frame between them and the
        entry, i.e. not made from inside nerfstudio's trainer or loader). `units`: a subpackage of the package
        (protocol/, data/, models/) counts as one module."""

        def unit(m: str) -> str:
            return ".".join(m.split(".")[:2]) if units else m

        calls = [c for c in self.calls if not (protocol_only and c["library"])]
        order: Dict[str, int] = {}
        modules: Dict[str, Dict] = {}
        qualified, per_module, bare = set(), set(), set()
        sites: Dict[Tuple, Dict] = {}
        lower: Dict[str, set] = {}
        for m, deps in import_lower(self.package).items():
            lower.setdefault(unit(m), set()).update(unit(d) for d in deps)
        for c in calls:
            module, func = unit(c["callee"][0]), c["callee"][1]
            seen = module in order
            order.setdefault(module, len(order))
            m = modules.setdefault(module, {"calls": 0, "functions": set(), "names": set()})
            m["calls"] += 1
            m["functions"].add(func)
            for name in c["received"]:
                m["names"].add(name)
                bare.add(name)
                per_module.add(f"{module}:{name}")
                qualified.add(f"{module}.{func}:{name}")
            if c["site"] is None or unit(c["site"][0]) == module:
                continue
            key = (*c["site"], module, func)
            s = sites.setdefault(key, {"events": 0, "on_path": False, "revisit": seen, "names": set()})
            s["events"] += 1
            s["on_path"] |= module in map(unit, c["path"])
            s["names"].update(c["received"])

        def rows(keep) -> List[Dict]:
            return [
                {
                    "from": f"{k[0]}.{k[1]}:{k[2]}",
                    "to": f"{k[3]}.{k[4]}",
                    "names": sorted(s["names"]),
                    "events": s["events"],
                }
                for k, s in sites.items()
                if keep(k, s)
            ]

        defs = {
            "returns": rows(lambda k, s: k[3] in lower.get(unit(k[0]), ())),  # into a module the caller imports
            "crossings": rows(lambda k, s: True),
            "returns_earlier": rows(lambda k, s: order[k[3]] < order.get(unit(k[0]), len(order))),
            "returns_on_path": rows(lambda k, s: s["on_path"]),
            "returns_revisits": rows(lambda k, s: s["revisit"]),
        }
        counts = {"modules": len(order), "returns": len(defs["returns"]), "names": len(bare)}
        counts.update({k: len(v) for k, v in defs.items() if k != "returns"})
        counts.update(
            names_without_self=len(bare - {"self"}),
            module_names=len(per_module),
            function_names=len(qualified),
            flow_calls=len(calls),
        )
        return {
            "counts": counts,
            "modules": {
                m: {
                    "order": order[m],
                    "calls": v["calls"],
                    "functions": sorted(v["functions"]),
                    "names": sorted(v["names"]),
                }
                for m, v in modules.items()
            },
            "names": sorted(bare),
            "function_names": sorted(qualified),
            **defs,
        }

    def report(self) -> Dict:
        return {
            "protocol": self.summary(True),
            "all_calls": self.summary(False),
            "protocol_units": self.summary(True, units=True),
            "all_calls_units": self.summary(False, units=True),
            "tracked_values": len(self.tracked),
            "skipped_leaves": self.skipped,
            "built_from_config": sorted({lab for _, lab in self.derived.values()}),
        }


_STDLIB = None


def _stdlib(filename: str) -> bool:
    """Python's own library (dataclasses, contextlib, generated code): looked through like the package's frames."""
    global _STDLIB
    if _STDLIB is None:
        import sysconfig

        _STDLIB = (sysconfig.get_paths()["stdlib"], sysconfig.get_paths()["platstdlib"])
    if filename.startswith("<"):
        return True
    return filename.startswith(_STDLIB) and "site-packages" not in filename


def import_lower(package: str) -> Dict[str, set]:
    """{module: the package's modules it imports, directly or through others} (imports inside functions too)."""
    import ast

    direct: Dict[str, set] = {}
    for name, mod in list(sys.modules.items()):
        if not (name == package or name.startswith(package + ".")) or not getattr(mod, "__file__", None):
            continue
        try:
            tree = ast.parse(Path(mod.__file__).read_text())
        except (OSError, SyntaxError, ValueError):
            continue
        base = name if mod.__file__.endswith("__init__.py") else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                origin = node.module or ""
                if node.level:
                    parts = base.split(".")
                    origin = ".".join(parts[: len(parts) - node.level + 1] + ([origin] if origin else []))
                deps.add(origin)
                deps.update(f"{origin}.{a.name}" for a in node.names)
        direct[name] = {d for d in deps if d in sys.modules and d.startswith(package) and d != name}
    closure: Dict[str, set] = {}
    for name, deps in direct.items():
        seen, todo = set(), list(deps)
        while todo:
            d = todo.pop()
            if d not in seen:
                seen.add(d)
                todo.extend(direct.get(d, ()))
        closure[name] = seen - {name}
    return closure


# -- one tiny real pipeline


def _protocol():
    try:
        from reliable_depth.protocol.config import PipelineConfig, SupervisionConfig, TrainConfig
        from reliable_depth.protocol.run import run_pipeline
    except ImportError:  # before the protocol package (b81a42b): one module
        from reliable_depth.pipeline import PipelineConfig, SupervisionConfig, TrainConfig, run_pipeline
    return PipelineConfig, SupervisionConfig, TrainConfig, run_pipeline


def _preimport() -> None:
    """Import the package and the nerfstudio parts a run uses before tracing (imports are not the flow)."""
    import importlib
    import pkgutil

    import reliable_depth

    for info in pkgutil.walk_packages(reliable_depth.__path__, "reliable_depth."):
        if "_raster_kernels" not in info.name:
            importlib.import_module(info.name)
    import nerfstudio.scripts.train  # noqa: F401
    import nerfstudio.utils.eval_utils  # noqa: F401


def tree_commit(package_dir: Path) -> Dict:
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=package_dir, capture_output=True, text=True).stdout.strip()

    return {
        "commit": git("rev-parse", "HEAD"),
        "package_commit": git("log", "-1", "--format=%H", "--", "."),  # the last commit that changed the package
        "dirty": bool(git("status", "--porcelain", "--", ".")),
        "package": str(package_dir),
    }


def trace_pipeline(work: Path, iters: int = 6, save_every: int = 4) -> Dict:
    """Prepare the bundled scene in `work`, run the pipeline on it under the tracer; the tree's counts."""
    os.environ.setdefault("TORCHDYNAMO_DISABLE", "1")
    import reliable_depth
    from reliable_depth.data.bundled import BUNDLED_ROOT, BUNDLED_SEQUENCE
    from reliable_depth.data.kitti import SplitSpec, prepare_kitti

    PipelineConfig, SupervisionConfig, TrainConfig, run_pipeline = _protocol()
    scene = work / "scene"
    prepare_kitti(
        BUNDLED_ROOT, BUNDLED_SEQUENCE, scene, SplitSpec(subsample=2, test_every=5), downscale=2, max_points=3000
    )
    cfg = PipelineConfig(
        data=scene,
        output=work / "run",
        # init pinned to lidar: every tree traced so far ran it as its default (the default is random since flow2)
        train=TrainConfig(iters=iters, save_every=save_every, device="cpu", init="lidar"),
        supervision=SupervisionConfig(lam=0.05),
    )
    cfg = fresh(cfg)
    _preimport()
    tracer = FlowTracer("reliable_depth")
    tracer.track(cfg)
    log: List[str] = []
    tracer.run(lambda: run_pipeline(cfg, log=log.append))
    out = tracer.report()
    out["tree"] = tree_commit(Path(reliable_depth.__file__).parent)
    out["run"] = {
        "iters": iters,
        "save_every": save_every,
        "device": "cpu",
        "scene": "bundled frames, downscale 2",
        "log_tail": log[-3:],
    }
    return out


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--label", required=True, help="key of this tree in the output file (e.g. b81a42b, main)")
    ap.add_argument("--out", type=Path, default=Path("docs/results/config_flow.json"))
    ap.add_argument("--iters", type=int, default=6)
    ap.add_argument("--save-every", type=int, default=4)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="config_flow-") as tmp:
        result = trace_pipeline(Path(tmp), args.iters, args.save_every)
    data = json.loads(args.out.read_text()) if args.out.exists() else {}
    data["about"] = {
        "tool": "tools/config_flow.py (its docstring states the rule)",
        "issue_21_on_b81a42b": {"modules": 8, "returns": 26, "names": 105},
        "headline": "trees.<label>.protocol.counts: modules, returns (call sites into a module the caller imports), "
        "names (distinct parameter names); function_names: distinct module.function:param",
        "variants": "all_calls: also the calls made from inside nerfstudio (the trainings, the loader); *_units: a "
        "subpackage (protocol/, data/, models/) counts as one module",
    }
    data.setdefault("trees", {})[args.label] = result
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = args.out.with_suffix(".json.tmp")
    tmp_out.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp_out, args.out)
    c = result["protocol"]["counts"]
    print(
        f"{args.label} ({result['tree']['commit'][:7]}): {c['modules']} modules, {c['returns']} returns, "
        f"{c['names']} names ({c['function_names']} function:param) -> {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
