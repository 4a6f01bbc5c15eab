"""The one entry point of the benchmarks: `python -m benchmarks <topic> [phase ...] [options]`, `--list`.

A topic is a module of this package. A topic with phases declares them in `PHASES` (name -> Phase, in the order of a
full run, which is the default unless `DEFAULT` names the phases of a run without any) and its options in
`add_arguments(parser)`; optionally `GROUPS` (a name for a list of phases), `check(args, parser)` (bad input:
parser.error), `start(args)` (before the first phase) and `finish(args, results) -> int` (after the last: merge, tables;
its exit status). Each phase marked `isolated` runs in a freshly spawned interpreter of its own, the others in this one;
`--in-process` runs them all here (quicker: the tests, debugging). A failing phase (one that raises, or returns False
having recorded its own error) does not stop the ones after it; the run then exits 1 naming it. A topic without phases
is its module's `main()`, handed the rest of the command line. Phases are named as words or as `--phases a,b` (the same
list, comma-separated).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from benchmarks.common import in_fresh_process

TOPICS = {
    "gpu": "benchmarks.gpu",
    "cpu": "benchmarks.cpu",
    "cpu_step": "benchmarks.cpu_step",
    "cpu_composite": "benchmarks.cpu_composite",
    "kernel_check": "benchmarks.kernel_check",
    "throughput": "benchmarks.throughput",
    "depth_losses": "benchmarks.depth_losses",
    "priors": "benchmarks.priors",
    "pack": "benchmarks.scenes",
}


@dataclass(frozen=True)
class Phase:
    run: Callable[[argparse.Namespace], Any]
    """Measures and records; what it returns goes to the topic's `finish` (it must pickle when isolated)."""
    description: str
    isolated: bool = True
    """In a fresh process of its own: its peak memory and timings untouched by the phases before it."""


def run_phases(
    phases: Dict[str, Phase], names: Sequence[str], args: argparse.Namespace, in_process: bool = False
) -> Tuple[Dict[str, Any], List[str]]:
    """Run the named phases in order: what each returned, and the names of those that failed."""
    results, failed = {}, []
    for name in names:
        phase = phases[name]
        try:
            if phase.isolated and not in_process:
                result = in_fresh_process(phase.run, args)
            else:
                result = phase.run(args)
        except Exception:  # noqa: BLE001 - the later phases still run; the exit status says this one failed
            traceback.print_exc()
            failed.append(name)
            continue
        if result is False:
            failed.append(name)
        else:
            results[name] = result
    return results, failed


def summary(topic: str) -> str:
    """The first line of a topic's docstring."""
    return (importlib.import_module(TOPICS[topic]).__doc__ or "").strip().splitlines()[0]


def listing(topic: Optional[str] = None) -> str:
    """Every topic with its phases (or one topic's)."""
    lines = []
    for name in [topic] if topic else TOPICS:
        module = importlib.import_module(TOPICS[name])
        phases: Dict[str, Phase] = getattr(module, "PHASES", {})
        lines.append(f"{name}: {summary(name)}")
        lines += [f"    {p:18s} {ph.description}" for p, ph in phases.items()]
        lines += [f"    {g:18s} = {' '.join(ps)}" for g, ps in getattr(module, "GROUPS", {}).items()]
        if hasattr(module, "DEFAULT"):
            lines.append(f"    {'(no phase named)':18s} = {' '.join(module.DEFAULT)}")
    return "\n".join(lines)


def expand(parser: argparse.ArgumentParser, module, words: Sequence[str]) -> List[str]:
    """Phase and group names -> phase names in the order given (default: all); an unknown one is a parser error."""
    groups = getattr(module, "GROUPS", {})
    names: List[str] = []
    for word in words:
        if word not in module.PHASES and word not in groups:
            parser.error(f"unknown phase {word!r} (choose from {', '.join([*module.PHASES, *groups])})")
        names += groups.get(word, [word])
    return names or list(getattr(module, "DEFAULT", module.PHASES))


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "--list"):
        print(
            f"usage: python -m benchmarks <topic> [phase ...] [options]   (topic --help for its options)\n\n{listing()}"
        )
        return 0 if argv else 2
    topic, rest = argv[0], argv[1:]
    if topic not in TOPICS:
        print(f"python -m benchmarks: unknown topic {topic!r} (choose from {', '.join(TOPICS)})", file=sys.stderr)
        return 2
    module = importlib.import_module(TOPICS[topic])
    prog = f"python -m benchmarks {topic}"
    if not hasattr(module, "PHASES"):
        sys.argv = [prog, *rest]
        return module.main() or 0
    parser = argparse.ArgumentParser(
        prog=prog, description=module.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("phases", nargs="*", metavar="PHASE", help="phases or groups (--list; default: every phase)")
    parser.add_argument("--phases", dest="phase_list", default="", metavar="A,B", help="phases, comma-separated")
    parser.add_argument("--list", action="store_true", help="list the phases and exit")
    parser.add_argument("--in-process", action="store_true", help="run every phase in this process (tests, debugging)")
    module.add_arguments(parser)
    args = parser.parse_intermixed_args(rest)
    if args.list:
        print(listing(topic))
        return 0
    args.phases = expand(parser, module, [*args.phases, *filter(None, args.phase_list.split(","))])
    if hasattr(module, "check"):
        module.check(args, parser)
    if hasattr(module, "start"):
        module.start(args)
    results, failed = run_phases(module.PHASES, args.phases, args, args.in_process)
    status = module.finish(args, results) if hasattr(module, "finish") else 0
    if failed:
        print(f"{prog}: failed phases: {' '.join(failed)}", file=sys.stderr)
        return 1
    return status or 0
