"""`mars experiment`: the paper's simulation results, rerun and reported beside the paper's.

One module per experiment (``abstraction``, ``tracking``, ``payload``, ``ablation``, ``agile``,
``scaling``, ``magnets``, ``faults``, ``docking``, ``transport``), each with ``TITLE`` and
``run(ctx) -> Report``.
Closed-loop runs are `cases.Case` values flown by the in-process loop (`sim_bridge.closed_loop`),
in parallel over ``--jobs``; ``faults`` flies `mars fly` processes instead.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from sim_bridge.experiments.provenance import Provenance, provenance

NAMES = ("abstraction", "tracking", "payload", "ablation", "agile", "scaling", "magnets",
         "faults", "docking", "transport")


@dataclass(frozen=True)
class Context:
    """Where an experiment writes, how much it runs, on how many processes."""

    out: Path
    quick: bool = False
    jobs: int = 1
    progress: Callable[[str, int, int], None] | None = None
    profile: str = "realistic"  # the plant every closed-loop case flies against
    seed: int = 0  # draws the true plant, sensors and turbulence


@dataclass
class Report:
    """What one experiment found: Markdown sections, every number (JSON) and its figures."""

    name: str
    title: str
    sections: list[str] = field(default_factory=list)
    data: dict[str, object] = field(default_factory=dict)
    plots: list[Path] = field(default_factory=list)

    def command(self, ctx: Context) -> str:
        """The command line that makes this report."""
        return (f"mars experiment {self.name}{' --quick' if ctx.quick else ''}"
                + (f" --profile {ctx.profile}" if ctx.profile != "realistic" else "")
                + (f" --seed {ctx.seed}" if ctx.seed != 0 else ""))

    def markdown(self, ctx: Context, wall_s: float, made: Provenance) -> str:
        mode = "quick (`--quick`: one lap, reduced grid)" if ctx.quick else "full"
        head = [f"# {self.title}", "",
                f"Command: `{self.command(ctx)}` ({mode}); {wall_s:.0f} s on {ctx.jobs} "
                f"process(es); made at {made.text()}. Plant: "
                f"**{ctx.profile}**, seed {ctx.seed}"
                + (" (rotor-speed dynamics, drag, ground effect, a mismatched plant drawn with "
                   "mismatch 1, motion capture at 120 Hz with 8 ms latency and noise, IMUs; "
                   "the controller flies on its estimator's state and is judged on the "
                   "simulator's truth)." if ctx.profile == "realistic" else
                   " (the controller's own model, exact state)."), ""]
        figures = [f"![{p.stem}]({Path(os.path.relpath(p, ctx.out)).as_posix()})"
                   for p in self.plots]
        return "\n".join(head + self.sections + (["", *figures] if figures else [])) + "\n"

    def write(self, ctx: Context, wall_s: float, made: Provenance | None = None
              ) -> tuple[Path, Path]:
        """The report and its JSON; ``made``: the code's provenance as the run began (default:
        now)."""
        ctx.out.mkdir(parents=True, exist_ok=True)
        made = made or provenance()
        md = ctx.out / "report.md"
        md.write_text(self.markdown(ctx, wall_s, made))
        js = ctx.out / "results.json"
        self.data.update({"experiment": self.name, "quick": ctx.quick, "wall_s": wall_s,
                          "profile": ctx.profile, "seed": ctx.seed,
                          "command": self.command(ctx), "made": made.as_dict(),
                          "report": str(md), "plots": [str(p) for p in self.plots]})
        js.write_text(json.dumps(self.data, indent=1, default=_plain))
        return md, js


def _plain(value: object) -> object:
    """JSON for numpy scalars and paths."""
    if hasattr(value, "item"):
        return value.item()  # type: ignore[union-attr]
    return str(value)


def md_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A Markdown table; floats are printed as given (format them first)."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def run_experiment(name: str, ctx: Context) -> Report:
    """Run one experiment into ``ctx.out`` and write its report and JSON."""
    import importlib

    if name not in NAMES:
        raise ValueError(f"unknown experiment {name!r} (known: {', '.join(NAMES)}, all)")
    module = importlib.import_module(f"sim_bridge.experiments.{name}")
    made = provenance()  # the code that runs is the code checked out now
    t0 = time.monotonic()
    report: Report = module.run(ctx)
    report.write(ctx, time.monotonic() - t0, made)
    return report
