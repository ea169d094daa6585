"""The ``bpp3d`` command line. Bad input gives one line on stderr and exit code 2."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer
from typer.core import TyperGroup


class _Group(TyperGroup):
    """The command list gives each command's first sentence whole (click cuts it at the
    width, with "...")."""

    def format_commands(self, ctx, formatter) -> None:
        rows = []
        for name in self.list_commands(ctx):
            cmd = self.get_command(ctx, name)
            if cmd is not None and not cmd.hidden:
                rows.append((name, cmd.get_short_help_str(limit=1000)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


def _example(command: str, needs: str = "") -> str:
    """A command's epilog, the last lines of its --help: one example command line and what
    it needs, kept as written (``\\b``: click does not re-wrap the paragraph)."""
    return f"\b\nExample: {command}" + (f"\n  ({needs})" if needs else "")


_PLACEMENTS = "p.jsonl from bpp3d evaluate --episodes 5 --save-placements p.jsonl"

# Help is click's plain formatter, not rich's panels: it wraps to the terminal, at most 80
# columns (80 in a pipe), where rich's option tables squeeze the help into a column a few
# words wide and cut long option names and metavars with "…".
app = typer.Typer(cls=_Group, add_completion=False, no_args_is_help=True,
                  rich_markup_mode=None,
                  help="bpp3d — online 3D bin packing for palletizing robots.",
                  epilog=_example("bpp3d evaluate --policy br --episodes 10"))


def _package_version() -> str:
    """The installed distribution's version, else the source tree's ``bpp3d.__version__``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("bpp3d")
    except PackageNotFoundError:
        from bpp3d import __version__

        return __version__


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"bpp3d {_package_version()}")
        raise typer.Exit()


@app.callback()
def _options(version: bool = typer.Option(False, "--version", is_eager=True,
                                          callback=_print_version,
                                          help="Print the version and exit.")) -> None:
    pass


class UserError(Exception):
    """An input problem: reported as one line, exit code 2."""


def _floats(flag: str, text: Optional[str], n: int) -> Optional[tuple[float, ...]]:
    """``"a,b,..."`` as ``n`` numbers (None stays None); else a one-line error."""
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n:
        raise UserError(f"{flag} needs {n} comma-separated numbers, got {text!r}")
    return vals


def _fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _out(path: Optional[Path]) -> None:
    """Fail before any work when an output file cannot be written."""
    if path is None:
        return
    parent = path.resolve().parent
    if not parent.is_dir():
        raise UserError(f"output folder {parent} does not exist")
    if path.is_dir():
        raise UserError(f"output {path} is a folder")


def _rule_list(rules: str) -> list[str]:
    """``--rules`` as rule names; a ``k=v`` token without a name is one more option of the
    rule before it (``stacking_tree:lp=2,mu=0.25,centroid`` is two rules)."""
    names: list[str] = []
    for tok in (t.strip() for t in rules.split(",")):
        if tok and "=" in tok and ":" not in tok and names:
            names[-1] += "," + tok
        elif tok:
            names.append(tok)
    return names


def _dataset(name: str, resolution: Optional[int], nonunit: bool = False):
    """A named test set (rs/cut1/cut2 or a transfer kind, 2000 sequences) or a sequence file.

    A file keeps its own bin size unless ``--resolution`` is given (then they must agree).
    """
    from bpp3d.core import datasets

    if name in datasets.ALL_KINDS:  # the test seed at any grid: --resolution 20 --nonunit
        # is the 100×100 non-unit test set on the 5 cm lattice, box for box
        return datasets.test_set(name, 10 if resolution is None else resolution,
                                 nonunit=nonunit)
    p = Path(name)
    if not p.exists():
        raise UserError(f"unknown dataset {name!r}: not one of {', '.join(datasets.ALL_KINDS)} "
                        f"and no such file")
    return datasets.load(p, bin_size=None if resolution is None else (resolution,) * 3)


def _print_table(t: Table) -> None:
    """Print a results table whole on stdout. Into a pipe or a file it takes the width it
    needs (rich would cut it to 80 columns, ending cells in an ellipsis); in a narrower
    terminal a cell too wide folds onto the next line instead of losing its end."""
    from rich.console import Console

    for c in t.columns:
        c.overflow = "fold"
    con = Console()
    if not con.is_terminal:
        wide = con.measure(t, options=con.options.update_width(1000)).maximum
        con = Console(width=max(con.width, wide))
    con.print(t)


def _run(fn):
    """Run ``fn`` turning expected errors into one line and exit code 2 (a missing optional
    dependency too: the line names the extra to install)."""
    from bpp3d.core.datasets import DatasetError
    from bpp3d.extras import missing_extra

    try:
        return fn()
    except typer.Exit:
        raise
    except ImportError as e:
        m = missing_extra(e, "this command")
        if m is None:
            raise
        _fail(str(m))
    except (UserError, DatasetError, OSError, ValueError, FileNotFoundError, IsADirectoryError,
            PermissionError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        _fail(msg)
    except KeyboardInterrupt:
        _fail("interrupted")


@app.command(epilog=_example("bpp3d generate --kind rs --count 100 -o rs.npz"))
def generate(
    kind: str = typer.Option(..., "--kind", help="rs | cut1 | cut2 | rs64 | rs-skew | "
                             "guillotine | mix (each sequence one of the six)"),
    count: int = typer.Option(2000, "--count", min=1),
    resolution: int = typer.Option(10, "--resolution", help="bin R×R×R"),
    seed: int = typer.Option(0, "--seed"),
    nonunit: bool = typer.Option(False, "--nonunit", help="non-unit item sizes (section 5.4)"),
    output: Path = typer.Option(..., "-o", "--output", help="FILE.npz | .json | .csv | .pt"),
):
    """Generate a benchmark sequence set (section 4.2)."""
    def go():
        from bpp3d.core import datasets

        _out(output)
        ss = datasets.generate(kind, count, resolution, seed, nonunit=nonunit)
        datasets.save(ss, output)
        n = sum(len(s) for s in ss.sequences)
        typer.echo(f"wrote {len(ss)} {kind} sequences ({n} items, bin {ss.bin_size}) to {output}")
    _run(go)


@app.command(epilog=_example("bpp3d evaluate --policy br --dataset rs --episodes 10"))
def evaluate(
    policy: str = typer.Option("dblf", "--policy", help="heuristic name, pretrained:NAME, "
                               "PATH.pt or sb3:PATH.zip (a MaskablePPO model of the flat "
                               "env); "
                               "MODEL+critic[:top=N,samples=K] picks among the model's N best "
                               "placements by its critic, brf+fits[:top=N,samples=K] among "
                               "brf's by the next items that still fit (one-step lookaheads)"),
    dataset: Optional[str] = typer.Option(
        None, "--dataset", help="rs | cut1 | cut2 | rs64 | rs-skew | guillotine | FILE "
        "(default rs)"),
    suite: Optional[str] = typer.Option(
        None, "--suite", help="transfer: every --policies policy on each set no model was "
        "trained on (rs64, rs-skew, guillotine), paired against br; --episodes a set "
        "(default 200)"),
    policies: Optional[str] = typer.Option(
        None, "--policies", help="with --suite: comma-separated policies (default br and "
        "every shipped model of the grid)"),
    resolution: Optional[int] = typer.Option(
        None, "--resolution", help="bin R×R×R (default 10; a file's own bin size)"),
    stability: str = typer.Option("stacking_tree", "--stability", help="feasibility rule"),
    episodes: Optional[int] = typer.Option(None, "--episodes", min=1),
    seed: int = typer.Option(0, "--seed"),
    workers: int = typer.Option(1, "--workers", min=1),
    threads: int = typer.Option(1, "--threads", min=1, max=256, help="torch threads in each "
                                "process, for a model policy (more help a batched search "
                                "when cores are idle)"),
    ray: Optional[str] = typer.Option(None, "--ray", help="Ray address: episodes as cluster "
                                      "tasks, or with --search-workers > 1 the search workers "
                                      "as actors; 'local' starts one on 127.0.0.1"),
    lookahead: int = typer.Option(1, "--lookahead", min=1, help="BPP-k: items the planner sees"),
    search: Optional[str] = typer.Option(None, "--search", help="mcts | brute: search virtual "
                                         "orders of the k items (default mcts when k > 1)"),
    simulations: int = typer.Option(200, "--simulations", min=1, help="MCTS simulations"),
    search_workers: int = typer.Option(1, "--search-workers", min=1,
                                       help="root-parallel MCTS processes"),
    time_budget: float = typer.Option(0.0, "--time-budget", min=0.0,
                                      help="MCTS milliseconds per decision (0: none); "
                                      "--simulations still caps the search"),
    search_batch: int = typer.Option(8, "--search-batch", min=1,
                                     help="MCTS simulations run in lockstep, the policy's "
                                     "calls batched (1: plain serial UCT)"),
    plans: str = typer.Option("buildable", "--plans", help="virtual plans must be buildable in "
                              "arrival order (buildable) or not (any: the paper's plain reading)"),
    partial: bool = typer.Option(True, "--partial-plans/--no-partial-plans",
                                 help="when no order places all k items, score plans by the "
                                 "items placed before the first that fails (else the plain "
                                 "policy decides)"),
    node_sampling: str = typer.Option("normal", "--node-sampling",
                                      help="normal | random | 1/x | 5^x | (1/5)^x | fixed"),
    virtual_rule: str = typer.Option("same", "--virtual-rule", help="the rule of the "
                                     "search's virtual items: same (as --stability) or tree "
                                     "(the plain stacking tree, no LP rescue; faster)"),
    reorder: bool = typer.Option(False, "--reorder", help="with --policy bph: place any of the "
                                 "k visible items (BPP-k with re-ordering)"),
    nonunit: bool = typer.Option(False, "--nonunit"),
    drift_cm: float = typer.Option(0.0, "--drift-cm", help="placement drift: a box lands up "
                                   "to ± this off its LP (cm on a 1 m bin side; whole cells, "
                                   "stochastic rounding)"),
    drift_prob: float = typer.Option(0.0, "--drift-prob", help="the share of boxes that "
                                     "drift"),
    density: Optional[str] = typer.Option(None, "--density", metavar="LO,HI",
                                          help="each box's density drawn from [LO, HI] "
                                          "(relative; its mass weighs in the rule)"),
    fragile: Optional[str] = typer.Option(None, "--fragile", metavar="P,LO,HI",
                                          help="a box is fragile with probability P and "
                                          "then carries at most C x its own mass, C in "
                                          "[LO, HI] (the rule's load limits)"),
    save_placements: Optional[Path] = typer.Option(None, "--save-placements",
                                                   help="JSONL, with mass and max_load"),
    json_out: Optional[Path] = typer.Option(None, "--json"),
):
    """Pack a test set with a policy; report utilization, items and decision time."""
    def go():
        from rich.console import Console
        from rich.progress import Progress
        from rich.table import Table

        from bpp3d.agents.registry import get_policy
        from bpp3d.evaluate import evaluate as run_eval, placements_jsonl, write_atomic
        from bpp3d.stability.rules import get_rule

        from bpp3d.env.drift import DriftModel

        if suite is not None:
            if (save_placements is not None or nonunit or lookahead > 1 or search is not None
                    or reorder or drift_cm or drift_prob or ray is not None):
                raise UserError("--suite takes only --policies, --episodes, --resolution, "
                                "--stability, --seed, --workers and --json")
            return _suite(suite, policies, dataset, episodes, resolution, stability, seed,
                          workers, json_out)
        if policies is not None:
            raise UserError("--policies needs --suite (one policy: --policy)")
        get_policy(policy)
        get_rule(stability)
        DriftModel(drift_cm, drift_prob)  # bad values: one line
        dens = _floats("--density", density, 2)
        frag = _floats("--fragile", fragile, 3)
        from bpp3d.core.items import Density, Fragile

        Density.of(dens)  # bad values: one line
        Fragile.of(frag)
        if plans not in ("buildable", "any"):
            raise UserError(f"unknown --plans {plans!r}; choose buildable or any")
        spec = None
        if search is not None or (lookahead > 1 and not reorder):  # evaluate() checks --reorder
            from bpp3d.search.lookahead import SearchConfig

            spec = {"method": search or "mcts", "simulations": simulations,
                    "workers": search_workers, "node_sampling": node_sampling,
                    "batch": search_batch, "partial": partial,
                    "time_budget": time_budget / 1000.0, "virtual_rule": virtual_rule}
            if plans == "any":
                spec["buildable"] = False
            SearchConfig(**spec)  # bad options: one line
        _out(save_placements)
        _out(json_out)
        ss = _dataset(dataset or "rs", resolution, nonunit)
        n = len(ss) if episodes is None else min(episodes, len(ss))
        with Progress(transient=True, console=Console(stderr=True)) as prog:
            task = prog.add_task(f"{policy} on {dataset or 'rs'}", total=n)
            res = run_eval(policy, ss, rule=stability, episodes=n, seed=seed, workers=workers,
                           record=save_placements is not None, ray_address=ray,
                           lookahead=lookahead, search=spec, reorder=reorder,
                           drift_cm=drift_cm, drift_prob=drift_prob,
                           density=dens, fragile=frag,
                           threads=threads,
                           progress=lambda k: prog.advance(task, k))
        s = res["summary"]
        s["dataset"] = dataset or "rs"
        la = f" · k={lookahead} {spec['method']}" if spec else ""
        if drift_cm > 0 and drift_prob > 0:
            la += f" · drift ±{drift_cm:g} cm p={drift_prob:g}"
        if dens:
            la += f" · density {dens[0]:g}–{dens[1]:g}"
        if frag:
            la += f" · fragile p={frag[0]:g} {frag[1]:g}–{frag[2]:g}×"
        t = Table(title=f"{policy} · {s['dataset']} · {s['bin']} · {stability}{la} · {n} episodes")
        for c in ("utilization", "items", "decision ms (median)", "decision ms (p99)"):
            t.add_column(c, justify="right")
        t.add_row(f"{100 * s['utilization_mean']:.1f}% ± {100 * s['utilization_std']:.1f}",
                  f"{s['items_mean']:.1f} ± {s['items_std']:.1f}",
                  f"{s['decision_ms_median']:.3f}", f"{s['decision_ms_p99']:.3f}")
        _print_table(t)
        if save_placements is not None:
            write_atomic(str(save_placements), placements_jsonl(res["episodes"], s["bin"]))
        if json_out is not None:
            write_atomic(str(json_out), json.dumps(s, indent=2) + "\n")
    _run(go)


def _suite(suite, policies, dataset, episodes, resolution, stability, seed, workers,
           json_out) -> None:
    """``evaluate --suite``: a table of set × policy, paired against br."""
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from bpp3d.evaluate import SUITES, evaluate_suite, suite_policies, write_atomic
    from bpp3d.stability.rules import get_rule

    if suite not in SUITES:
        raise UserError(f"unknown suite {suite!r}; choose from {', '.join(SUITES)}")
    if dataset is not None:
        raise UserError("--suite picks its own data sets; leave out --dataset")
    get_rule(stability)
    _out(json_out)
    res = 10 if resolution is None else resolution
    names = ([p.strip() for p in policies.split(",") if p.strip()] if policies is not None
             else suite_policies(res))
    if not names:
        raise UserError("--policies names no policy")
    n = 200 if episodes is None else episodes
    total = len(SUITES[suite]) * len(dict.fromkeys(["br", *names])) * n
    with Progress(transient=True, console=Console(stderr=True)) as prog:
        task = prog.add_task(f"{suite} suite", total=total)
        out = evaluate_suite(suite, names, episodes=n, resolution=res, rule=stability,
                             seed=seed, workers=workers,
                             progress=lambda k: prog.advance(task, k))
    r0 = out["rows"][0]
    t = Table(title=f"{suite} · {res}×{res}×{res} · {stability} · "
              f"{r0['episodes']} sequences a set",
              caption=f"± standard error; Δ: paired difference against {out['baseline']} "
              "on the same sequences")
    for c in ("set", "policy", "utilization", f"Δ vs {out['baseline']}", "flag"):
        t.add_column(c, justify="left" if c in ("set", "policy", "flag") else "right",
                     no_wrap=c == "policy")
    for r in out["rows"]:
        base = r["policy"] == out["baseline"]
        t.add_row(r["dataset"], r["policy"],
                  f"{100 * r['utilization_mean']:.1f}% ± {100 * r['utilization_se']:.1f}",
                  "—" if base else f"{100 * r['diff_vs_baseline']:+.1f} ± "
                  f"{100 * r['diff_se']:.1f}",
                  f"below {out['baseline']}" if r["below"] else "")
    _print_table(t)
    if json_out is not None:
        write_atomic(str(json_out), json.dumps(out, indent=2) + "\n")


@app.command(epilog=_example("bpp3d pallets --policy br --pallets 1,4 --streams 1 --stream 300"))
def pallets(
    policy: str = typer.Option("br", "--policy", help="the per-pallet policy: a heuristic, "
                               "pretrained:NAME, PATH.pt or a one-step lookahead "
                               "(brf+fits)"),
    pallets_: str = typer.Option("2", "--pallets", help="open pallets N (≥ 1); several, "
                                 "comma-separated (1,2,4), run in one process"),
    choice: str = typer.Option("first_fit", "--pallet-choice",
                               help="first_fit | best_fit | best_fit_height; several, "
                               "comma-separated"),
    close: str = typer.Option("space", "--close",
                              help="which open pallet closes when none takes a box: space "
                              "(least room above its height map) | fullest; several, "
                              "comma-separated"),
    stream: int = typer.Option(1000, "--stream", min=1, help="boxes per stream"),
    streams: int = typer.Option(3, "--streams", min=1, help="streams (stream i: seed + i)"),
    dataset: str = typer.Option("rs", "--dataset", help="rs | cut1 | cut2"),
    resolution: int = typer.Option(10, "--resolution", help="pallet R×R×R"),
    stability: str = typer.Option("stacking_tree", "--stability", help="feasibility rule"),
    seed: int = typer.Option(0, "--seed"),
    json_out: Optional[Path] = typer.Option(None, "--json"),
):
    """Several pallets at once: each box of a stream goes to one of N open pallets; report
    pallets used against the volume lower bound ceil(Σ box volume / pallet volume), the
    utilization of the closed pallets (all; "full": closed during the stream, not the last N
    closed at its end), mean ± SE, and the decision time per box."""
    def go():
        from rich.console import Console
        from rich.table import Table

        from bpp3d.agents.registry import get_policy
        from bpp3d.core import datasets
        from bpp3d.evaluate import write_atomic
        from bpp3d.env.pallets import check_close
        from bpp3d.search.pallets import check_choice, check_pallets, evaluate_pallets
        from bpp3d.stability.rules import get_rule

        ns = [check_pallets(v.strip()) for v in pallets_.split(",") if v.strip()]
        choices = [check_choice(v.strip()) for v in choice.split(",") if v.strip()]
        closes = [check_close(v.strip()) for v in close.split(",") if v.strip()]
        if not ns or not choices or not closes:
            raise UserError("--pallets, --pallet-choice and --close must name at least one "
                            "value")
        if dataset not in datasets.KINDS:
            raise UserError(f"unknown dataset {dataset!r}; choose from "
                            f"{', '.join(datasets.KINDS)}")
        get_policy(policy)
        get_rule(stability)
        _out(json_out)
        rows = []
        for n in ns:
            for ch in choices:
                for cl in closes:
                    typer.echo(f"  {policy} · {n} pallet(s) · {ch} · close {cl} …", err=True)
                    rows.append(evaluate_pallets(policy, n, ch, streams=streams,
                                                 length=stream, kind=dataset,
                                                 resolution=resolution, seed=seed,
                                                 rule=stability, close=cl)["summary"])
        t = Table(title=f"{policy} · {dataset} {resolution}×{resolution} · {stability} · "
                  f"{streams} stream(s) of {stream} boxes")
        for c in ("N", "choice", "close", "used", "bound", "used/bound", "util.", "util. full",
                  "ms median", "ms p99"):
            t.add_column(c, justify="right")
        for s in rows:
            t.add_row(str(s["pallets"]), s["pallet_choice"], s["close"],
                      f"{s['pallets_used_mean']:.1f}",
                      f"{s['lower_bound_mean']:.1f}",
                      f"{s['ratio_mean']:.3f}±{s['ratio_se']:.3f}",
                      f"{100 * s['utilization_mean']:.1f}±{100 * s['utilization_se']:.1f}",
                      "-" if s["utilization_full_mean"] is None else
                      f"{100 * s['utilization_full_mean']:.1f}±"
                      f"{100 * s['utilization_full_se']:.1f}",
                      f"{s['decision_ms_median']:.3f}", f"{s['decision_ms_p99']:.3f}")
        _print_table(t)
        if any(s["unplaced"] for s in rows):
            typer.echo(f"boxes not placed (fit no empty pallet): "
                       f"{', '.join(str(s['unplaced']) for s in rows)}", err=True)
        if json_out is not None:
            out = rows[0] if len(rows) == 1 else {"runs": rows}
            write_atomic(str(json_out), json.dumps(out, indent=2) + "\n")
    _run(go)


@app.command(epilog=_example("bpp3d bench --quick --rules heuristic,stacking_tree"))
def bench(
    json_out: Optional[Path] = typer.Option(None, "--json"),
    quick: bool = typer.Option(False, "--quick", help="shorter env timing"),
    rules: str = typer.Option("none,heuristic,centroid,stacking_tree:lp=0,stacking_tree,"
                              "stacking_tree:drift=5cm", "--rules",
                              help="comma-separated rules (options allowed: "
                              "stacking_tree:lp=0; drift=5cm is 5 cm on a 1 m bin)",
                              show_default="none, heuristic, centroid, stacking_tree:lp=0, "
                              "stacking_tree, stacking_tree:drift=5cm"),
):
    """Mask time per rule (10×10, 100×100, ~30 items), env steps/s and a model's forward
    pass; medians, one core."""
    def go():
        from rich.console import Console
        from rich.table import Table

        from bpp3d import bench as B
        from bpp3d.stability.rules import get_rule

        names = _rule_list(rules)
        if not names:
            raise UserError("--rules: name at least one rule")
        for n in names:
            get_rule(B.at_resolution(n, 10))
        _out(json_out)
        r = B.run(quick=quick, rules=names)
        t = Table(title="feasibility mask, ms (median) — speed-up vs plain-Python reference")
        t.add_column("rule")
        for R in ("10", "100"):
            t.add_column(f"{R}×{R}", justify="right")
        for rule, d in r["mask_ms"].items():
            sp = r["speedup_vs_reference"].get(rule, {})
            t.add_row(rule, *(f"{d[R]:.4f}" + (f" (×{sp[R]:.0f})" if R in sp else "")
                              for R in ("10", "100")))
        _print_table(t)
        c = Console()
        c.print(f"scene items: {r['scene_items']}")
        c.print("env steps/s (random feasible actions): "
                + ", ".join(f"{R}×{R}: {v:,.0f}" for R, v in r["env_steps_per_s"].items()))
        c.print("bin copy / place+undo, µs: " + "; ".join(
            f"{R}×{R}: {d['copy']:.1f} / {d['place_undo']:.1f} "
            f"(with tree {d['copy_with_tree']:.1f} / {d['place_undo_with_tree']:.1f})"
            for R, d in r["bin_ops_us"].items()))
        pm = r["policy_ms"]
        if pm:
            c.print(f"{pm['policy']} greedy pass, ms (contiguous → channels-last): "
                    + "; ".join(f"{B} states {pm['nchw'][B]:.2f} → {pm['nhwc'][B]:.2f} "
                                f"(×{pm['nchw'][B] / pm['nhwc'][B]:.2f})" for B in pm["nchw"]))
        if json_out is not None:
            from bpp3d.evaluate import write_atomic

            write_atomic(str(json_out), json.dumps(r, indent=2) + "\n")
    _run(go)


@app.command("bench-service",
             epilog=_example("bpp3d bench-service --policy bph --clients 4 --seconds 5"))
def bench_service(
    policy: str = typer.Option("bph", "--policy"),
    resolution: int = typer.Option(10, "--resolution", help="grid of the 100 cm pallet"),
    clients: int = typer.Option(20, "--clients", min=1),
    seconds: float = typer.Option(10.0, "--seconds", min=1.0),
    no_journal: bool = typer.Option(False, "--no-journal"),
    stability: str = typer.Option("stacking_tree", "--stability", help="the server's rule"),
    json_out: Optional[Path] = typer.Option(None, "--json"),
):
    """Load test of the planning service: decisions/s and latency over loopback TCP, against
    the in-process decision time measured in the same run."""
    def go():
        from bpp3d.service import loadtest

        _out(json_out)
        if resolution <= 0 or 100 % resolution:
            raise UserError(f"--resolution must divide 100, got {resolution}")
        from bpp3d.stability.rules import get_rule

        get_rule(stability)  # a bad name fails here, not in the server
        r = loadtest.run(policy, resolution, clients, seconds, not no_journal,
                         stability=stability)
        lat, b = r["latency_ms"], r["baseline_in_process_ms"]
        if lat is None:
            raise UserError(f"no decision came back: {r['errors'][:1]}")
        typer.echo(f"{policy} {resolution}×{resolution}, {clients} clients, {r['seconds']:.1f} s: "
                   f"{r['decisions_per_s']:.0f} decisions/s · latency median {lat['median']:.2f}"
                   f" ms, p99 {lat['p99']:.2f} ms · in-process decision median {b['median']:.2f}"
                   f" ms, p99 {b['p99']:.2f} ms · errors {r['error_count']}")
        if json_out is not None:
            from bpp3d.io import write_text_atomic

            write_text_atomic(json_out, json.dumps(r, indent=1))
    _run(go)


@app.command(epilog=_example(
    "bpp3d train --algo a2c --steps 2000 --eval-episodes 10 --out run1"))
def train(
    dataset: str = typer.Option("rs", "--dataset", help="rs | cut1 | cut2 | mix (each "
                                "sequence one of rs, cut1, cut2, rs64, rs-skew, guillotine)"),
    resolution: int = typer.Option(10, "--resolution"),
    algo: str = typer.Option("acktr", "--algo", help="acktr | a2c | ppo"),
    n_steps: int = typer.Option(5, "--n-steps", min=1, help="rollout length (PPO: e.g. 32)"),
    steps: int = typer.Option(1_000_000, "--steps", min=1),
    envs: int = typer.Option(16, "--envs", min=1),
    stability: str = typer.Option("stacking_tree", "--stability"),
    lr: Optional[float] = typer.Option(None, "--lr",
                                       help="default: 0.25 acktr, 7e-4 a2c, 2.5e-4 ppo"),
    seed: int = typer.Option(0, "--seed"),
    eval_every: int = typer.Option(50_000, "--eval-every", min=1),
    eval_episodes: int = typer.Option(100, "--eval-episodes", min=1,
                                      help="held-out sequences per evaluation"),
    reward_beta: float = typer.Option(0.1, "--reward-beta",
                                      help="collision-free reward weight; 0 = ablation"),
    entrance: str = typer.Option("+x", "--entrance", help="side the arm enters: ±x, ±y"),
    no_mask: bool = typer.Option(False, "--no-mask", help="ablation: heads ignore the mask"),
    no_einf: bool = typer.Option(False, "--no-einf", help="ablation: ω = 0"),
    no_entropy: bool = typer.Option(False, "--no-entropy", help="ablation: ψ = 0"),
    no_cond: bool = typer.Option(False, "--no-cond", help="ablation: unconditioned heads"),
    action_space: str = typer.Option("decomposed", "--action-space",
                                     help="decomposed | unified (one 2·L·W head) | continuous"),
    heads: str = typer.Option("mlp", "--heads", help="decomposed x/y heads: mlp (the "
                              "paper's) | spatial (score maps over the grid)"),
    out: Path = typer.Option(..., "--out", help="run folder (checkpoints, TensorBoard logs)"),
    resume: bool = typer.Option(False, "--resume"),
    init: Optional[Path] = typer.Option(None, "--init", help="start from this checkpoint's "
                                        "weights (fine-tuning; a fresh optimizer)"),
    kl_clip: float = typer.Option(1e-4, "--kl-clip", help="ACKTR trust region"),
    fisher: str = typer.Option("raw", "--fisher", help="ACKTR's Fisher: of the raw heads "
                               "(raw) or of the masked distributions (masked)"),
    anneal: bool = typer.Option(False, "--anneal", help="lr (and ACKTR's kl_clip) decay "
                                "linearly to 0 over --steps"),
    rollout_workers: int = typer.Option(0, "--rollout-workers", min=0,
                                        help="worker processes for the envs (0: in-process)"),
    ray: Optional[str] = typer.Option(None, "--ray", help="Ray address: env shards and "
                                      "evaluation on the cluster; 'local' starts one"),
    bc: Optional[str] = typer.Option(None, "--bc", help="warm start: imitate this policy "
                                     "(e.g. br) before RL; kept as OUT/bc.pt"),
    bc_episodes: int = typer.Option(4000, "--bc-episodes", min=1),
    bc_epochs: int = typer.Option(10, "--bc-epochs", min=1),
    bc_lr: float = typer.Option(1e-3, "--bc-lr", min=0.0, help="Adam's rate for the imitation"),
    channels: int = typer.Option(64, "--channels", min=1, help="CNN width"),
    hidden: int = typer.Option(256, "--hidden", min=1, help="trunk vector size"),
    threads: int = typer.Option(1, "--threads", min=1, help="torch threads for the updates"),
    nonunit: bool = typer.Option(False, "--nonunit", help="non-unit item sizes (section 5.4)"),
    pool: int = typer.Option(1, "--pool", min=1, help="average-pool the trunk's feature map "
                             "P×P before its Linear layer (e.g. 2 at 50×50 and 100×100)"),
    drift_cm: float = typer.Option(0.0, "--drift-cm", help="placement drift in the envs and "
                                   "the evaluations: a box lands up to ± this off its LP (cm "
                                   "on a 1 m bin side); --resume keeps the run's own"),
    drift_prob: float = typer.Option(0.0, "--drift-prob", help="the share of boxes that "
                                     "drift"),
):
    """Train the decoupled actor-critic (section 3.3) on CPU."""
    def go():
        from rich.console import Console
        from rich.progress import Progress

        from bpp3d.extras import requires

        with requires("bpp3d train", extra="train"):
            from bpp3d.agents.actor_critic.train import TrainConfig, train as run_train
        from bpp3d import evaluate as E  # its held-out evaluations: the one `evaluate` runs
        from bpp3d.core import datasets
        from bpp3d.stability.rules import get_rule

        if dataset not in datasets.TRAIN_KINDS:
            raise UserError(f"unknown dataset {dataset!r}; choose from "
                            f"{', '.join(datasets.TRAIN_KINDS)}")
        if algo not in ("acktr", "a2c", "ppo"):
            raise UserError(f"unknown algorithm {algo!r}; choose acktr, a2c or ppo")
        if action_space not in ("decomposed", "unified", "continuous"):
            raise UserError(f"unknown action space {action_space!r}; choose decomposed, "
                            "unified or continuous")
        from bpp3d.env.drift import DriftModel

        get_rule(stability)
        DriftModel(drift_cm, drift_prob)  # bad values: one line
        datasets.generate(dataset, 1, resolution, 0, nonunit=nonunit)  # validates the resolution
        if heads not in ("mlp", "spatial"):
            raise UserError(f"unknown heads {heads!r}; choose mlp or spatial")
        if fisher not in ("raw", "masked"):
            raise UserError(f"unknown fisher {fisher!r}; choose raw or masked")
        if init is not None and not init.is_file():
            raise UserError(f"--init: no checkpoint at {init}")
        if bc is not None:
            from bpp3d.agents.registry import get_policy

            teacher = get_policy(bc)  # unknown names fail here, with the choices
            if hasattr(teacher, "factor"):  # a model teacher must play this grid
                teacher.factor((resolution,) * 3)
        cfg = TrainConfig(dataset=dataset, nonunit=nonunit, resolution=resolution, algo=algo,
                          steps=steps,
                          envs=envs, stability=stability, seed=seed, eval_every=eval_every,
                          eval_episodes=eval_episodes, checkpoint_every=eval_every,
                          reward_beta=reward_beta,
                          entrance=entrance, use_mask=not no_mask, conditional=not no_cond,
                          omega=0.0 if no_einf else 0.01, psi=0.0 if no_entropy else 0.01,
                          action_space=action_space, heads=heads,
                          n_steps=n_steps, rollout_workers=rollout_workers, ray=ray or "",
                          init=str(init) if init else "", anneal=anneal, kl_clip=kl_clip,
                          bc=bc or "", bc_episodes=bc_episodes, bc_epochs=bc_epochs,
                          bc_lr=bc_lr, fisher=fisher, channels=channels, hidden=hidden,
                          threads=threads,
                          pool=pool, drift_cm=drift_cm, drift_prob=drift_prob,
                          lr=lr if lr is not None else {"acktr": 0.25, "a2c": 7e-4,
                                                        "ppo": 2.5e-4}[algo])
        console = Console(stderr=True)
        with Progress(console=console) as prog:
            task = prog.add_task(f"{algo} {dataset}-{resolution}", total=steps)
            r = run_train(cfg, out, resume=resume, progress=lambda k: prog.advance(task, k),
                          log=lambda m: prog.console.print(m), evaluate=E.evaluate)
        typer.echo(f"best held-out utilization {100 * r['best_eval_utilization']:.1f}% "
                   f"after {r['step']} steps; checkpoints in {out}")
    _run(go)


@app.command("fit-after", epilog=_example(
    "bpp3d fit-after --episodes 20 --epochs 2 --out a.pt",
    "then --policy \"pretrained:rs-10+critic:top=2,brf=2,after=a.pt\""))
def fit_after(
    policy: str = typer.Option("pretrained:rs-10+critic:top=4,brf=4", "--policy",
                               help="the critic lookahead whose judge is learned "
                               "(MODEL+critic:OPTIONS)"),
    dataset: str = typer.Option("rs", "--dataset", help="the sequences played: a generator "
                                "kind (fresh sequences from --seed) or a sequence file"),
    resolution: int = typer.Option(10, "--resolution"),
    episodes: int = typer.Option(800, "--episodes", min=1),
    samples: int = typer.Option(32, "--samples", min=1, help="next-item draws per candidate "
                                "in the judge's targets"),
    explore: float = typer.Option(0.1, "--explore", min=0.0, max=1.0,
                                  help="share of decisions that take a random candidate"),
    seed: int = typer.Option(9001, "--seed", help="of the generated sequences and the draws; "
                             "keep it off the test and held-out seeds"),
    stability: str = typer.Option("stacking_tree", "--stability"),
    epochs: int = typer.Option(12, "--epochs", min=1),
    lr: float = typer.Option(1e-3, "--lr", min=0.0),
    rank_weight: float = typer.Option(1.0, "--rank-weight", min=0.0,
                                      help="weight of the within-decision ranking loss"),
    data: Optional[list[Path]] = typer.Option(None, "--data", help="after-states (.npz): "
                                              "read if the file exists, else collected and "
                                              "written there; repeat it to fit on several"),
    out: Path = typer.Option(..., "--out", help="the after-state network (.pt)"),
):
    """Fit an after-state network to a critic lookahead's judge (one pass, no masks)."""
    def go():
        from bpp3d.extras import requires

        import numpy as np

        with requires("bpp3d fit-after"):
            import torch

            from bpp3d.agents import afterstate
        from bpp3d.agents.critic import CriticLookahead
        from bpp3d.agents.registry import get_policy
        from bpp3d.core import datasets
        from bpp3d.stability.rules import get_rule

        _out(out)
        torch.set_num_threads(1)
        files = list(data or [])
        read = bool(len(files) > 1 or (files and files[0].is_file()))
        if read:
            parts = []
            for f in files:
                try:
                    with np.load(f) as z:
                        parts.append({k: z[k] for k in ("hm", "v", "g")})
                except Exception as e:
                    raise UserError(f"--data {f}: not an after-state file ("
                                    f"{str(e).splitlines()[0] if str(e) else type(e).__name__})")
            d = afterstate.concat(parts)
            typer.echo(f"read {len(d['v'])} after-states ({int(d['g'].max()) + 1} decisions) "
                       f"from {len(files)} file(s)", err=True)
            bin_size = (resolution,) * 3
            if d["hm"].shape[1:] != bin_size[:2]:
                raise UserError(f"--data: height maps of {d['hm'].shape[1:]} cells, not the "
                                f"{resolution}×{resolution} of --resolution")
        else:
            if files:
                _out(files[0])
            la = get_policy(policy)
            if not isinstance(la, CriticLookahead):
                raise UserError(f"--policy {policy!r} is not a critic lookahead "
                                "(MODEL+critic:OPTIONS)")
            get_rule(stability)
            if dataset in datasets.GENERATED_KINDS:
                seqs = datasets.generate(dataset, episodes, resolution, seed)
            else:
                seqs = _dataset(dataset, resolution)
            bin_size = seqs.bin_size
            la.base.factor(bin_size)

            def tick(i, n, k):
                if i % 50 == 0 or i == n:
                    typer.echo(f"{i}/{n} episodes, {k} after-states", err=True)
            d = afterstate.collect(la, seqs, rule=stability, episodes=episodes,
                                   samples=samples, explore=explore, seed=seed, progress=tick)
            if files:
                from bpp3d.io import atomic_write

                atomic_write(files[0], lambda f: np.savez_compressed(f, **d))
        net, hist = afterstate.fit(
            d, bin_size, epochs=epochs, lr=lr, rank_weight=rank_weight, seed=seed,
            progress=lambda r: typer.echo(
                f"epoch {r['epoch']}: loss {r['loss']:.3f}, held-out mse "
                f"{r.get('val_mse', float('nan')):.4f}, best candidate agreed "
                f"{100 * r.get('val_agreement', float('nan')):.1f}%", err=True))
        meta = {"data": [str(f) for f in files], "seed": seed, "history": hist}
        if not read:  # read files keep the settings they were collected with unsaid
            meta.update(policy=policy, dataset=dataset, episodes=episodes, samples=samples,
                        explore=explore, stability=stability)
        net.save(out, meta)
        typer.echo(f"wrote {out}: {len(d['v'])} after-states, held-out agreement "
                   f"{100 * hist[-1].get('val_agreement', float('nan')):.1f}%")
    _run(go)


@app.command("train-after", epilog=_example(
    "bpp3d train-after --iterations 2 --episodes 20 --out runs/td",
    "then --policy \"pretrained:rs-10+critic:top=2,brf=2,after=runs/td/best.pt\""))
def train_after(
    policy: str = typer.Option("pretrained:rs-10+critic:top=2,brf=2,after=pretrained:rs-10",
                               "--policy", help="the lookahead that plays (MODEL+critic or "
                               "brf+fits), with after=: the after-state network it starts "
                               "from and trains"),
    fresh: bool = typer.Option(False, "--fresh", help="start from an untrained network on "
                               "the bin's grid instead (the policy names no after=; seeded "
                               "by --seed)"),
    dataset: str = typer.Option("rs", "--dataset", help="the generator kind of the fresh "
                                "training and held-out sequences"),
    resolution: int = typer.Option(10, "--resolution"),
    nonunit: bool = typer.Option(False, "--nonunit", help="non-unit cartons (sides on a 5 cm "
                                 "lattice: --resolution 20 holds them exactly)"),
    iterations: int = typer.Option(25, "--iterations", min=1),
    episodes: int = typer.Option(300, "--episodes", min=1, help="fresh sequences an iteration"),
    lam: float = typer.Option(0.7, "--lambda", min=0.0, max=1.0, help="of the λ-returns"),
    lr: float = typer.Option(1e-4, "--lr", min=0.0),
    explore: float = typer.Option(0.1, "--explore", min=0.0, max=1.0,
                                  help="share of decisions that take a random candidate"),
    buffer: int = typer.Option(4, "--buffer", min=1, help="fit on the last N iterations' "
                               "episodes"),
    epochs: int = typer.Option(2, "--epochs", min=1, help="passes over the buffer an iteration"),
    seed: int = typer.Option(30_000, "--seed", help="iteration i plays generate(DATASET, "
                             "EPISODES, R, SEED + i); keep it off the test and held-out seeds"),
    eval_episodes: int = typer.Option(200, "--eval-episodes", min=1, help="held-out "
                                      "sequences (seed 10,000, as scripts/heldout.py's)"),
    stability: str = typer.Option("stacking_tree", "--stability"),
    out: Path = typer.Option(..., "--out", help="a folder: best.pt (best held-out), last.pt, "
                             "log.jsonl"),
):
    """Train an after-state network by TD(λ) on the returns of its own choices."""
    def go():
        import json

        from bpp3d.extras import requires

        with requires("bpp3d train-after"):
            import torch

            from bpp3d.agents import afterstate
        from bpp3d.agents.critic import CriticLookahead
        from bpp3d.agents.evaluation import evaluate
        from bpp3d.agents.fits import FitsLookahead
        from bpp3d.agents.registry import get_policy
        from bpp3d.core import datasets
        from bpp3d.stability.rules import get_rule

        if out.exists() and not out.is_dir():
            raise UserError(f"--out {out} is a file, not a folder")
        if not out.resolve().parent.is_dir():
            raise UserError(f"output folder {out.resolve().parent} does not exist")
        if dataset not in datasets.GENERATED_KINDS:
            raise UserError(f"--dataset {dataset!r}: a generator kind "
                            f"({', '.join(datasets.GENERATED_KINDS)})")
        get_rule(stability)
        torch.set_num_threads(1)
        la = get_policy(policy)
        if not isinstance(la, (CriticLookahead, FitsLookahead)) or la.cfg.keep or \
                (la.after is None) != fresh:
            raise UserError(f"--policy {policy!r}: a lookahead with after=NET and no keep= "
                            "(MODEL+critic:...,after=NET or brf+fits:...,after=NET), or "
                            "with --fresh one without after=")
        held = datasets.heldout(dataset, eval_episodes, resolution, nonunit=nonunit)
        if isinstance(la, CriticLookahead):
            la.base.factor(held.bin_size)
        if fresh:  # an untrained network on the proposer's grid (a critic's) or the bin's
            torch.manual_seed(seed)
            g = (la.base.model.cfg.L, la.base.model.cfg.W, la.base.H) \
                if isinstance(la, CriticLookahead) else tuple(int(v) for v in held.bin_size)
            la.after = afterstate.AfterstateNet(afterstate.AfterConfig(*g)).eval()
        out.mkdir(exist_ok=True)
        log = out / "log.jsonl"
        log.write_text("")

        def tick(row):
            with log.open("a") as f:
                f.write(json.dumps(row) + "\n")
            typer.echo(f"iteration {row['iter']}: held-out {row['heldout']:.2f}%, "
                       f"{row['ms']:.1f} ms a decision", err=True)

        meta = {"policy": policy, "fresh": fresh, "dataset": dataset, "nonunit": nonunit,
                "resolution": resolution, "lambda": lam, "lr": lr,
                "explore": explore, "buffer": buffer, "epochs": epochs, "seed": seed,
                "episodes": episodes, "stability": stability}

        def save(net, row, best):
            net.save(out / "last.pt", dict(meta, **row))
            if best:
                net.save(out / "best.pt", dict(meta, **row))

        la.after.save(out / "best.pt", dict(meta, iter=0))  # the start, until one beats it

        def heldout():  # the greedy lookahead on the held-out sequences
            s = evaluate(la, held, rule=stability)["summary"]
            return 100 * s["utilization_mean"], s["decision_ms_median"]

        rows = afterstate.train_td(la, la.after, dataset, iterations=iterations,
                                   episodes=episodes, bin_size=held.bin_size,
                                   heldout=heldout, rule=stability, lam=lam,
                                   lr=lr, explore=explore, buffer=buffer, epochs=epochs,
                                   seed=seed, nonunit=nonunit, save=save, progress=tick)
        top = max(rows, key=lambda r: r["heldout"])
        typer.echo(f"wrote {out / 'best.pt'}: iteration {top['iter']}, held-out "
                   f"{top['heldout']:.2f}% (the start {rows[0]['heldout']:.2f}%)")
    _run(go)


@app.command("physics-check",
             epilog=_example("bpp3d physics-check p.jsonl --index 0", _PLACEMENTS))
def physics_check(
    placements: Path = typer.Argument(..., help="a --save-placements JSONL file"),
    index: Optional[int] = typer.Option(None, "--index", min=0, help="only this bin (0-based)"),
    walls: bool = typer.Option(False, "--walls", help="simulate the bin's walls too"),
    load_tol: float = typer.Option(0.05, "--load-tol", min=0.0,
                                   help="boxes with a max_load: also count those whose "
                                   "Bullet top load exceeds (1 + this) x the limit"),
    json_out: Optional[Path] = typer.Option(None, "--json"),
):
    """Replay packed bins in PyBullet; report the first placement after which anything moved.

    The file is checked first (boxes outside the bin, overlapping or floating: exit 2). A bin's
    x side is taken as 1 m (the paper's pallet), whatever its resolution. Boxes keep their
    recorded mass; where any has a max_load (evaluate --fragile), each such box's load in
    Bullet (contact forces on its top) is checked against it: over at all, and over by more
    than --load-tol (Bullet's split over several supports is noisy).
    """
    def go():
        from rich.console import Console
        from rich.table import Table

        from bpp3d.evaluate import write_atomic
        from bpp3d.stability.physics import (check_record, check_record_loads,
                                             load_placements_jsonl)

        _out(json_out)
        if not placements.is_file():
            raise UserError(f"no placements file {placements}")
        recs = load_placements_jsonl(placements)
        if not recs:
            raise UserError(f"empty placements file {placements}")
        if index is not None:
            if index >= len(recs):
                raise UserError(f"--index {index}: the file has {len(recs)} bins")
            recs = [recs[index]]
        limits = any(isinstance(p, dict) and "max_load" in p
                     for rec in recs for p in rec["placements"])
        rows = []
        for i, rec in enumerate(recs):
            r = check_record(rec, walls)  # a PlacementError is one line (_run)
            rows.append({"bin": index if index is not None else i,
                         "placements": len(rec["placements"]),
                         "first_unstable": r.first_unstable, "moved_item": r.moved_item,
                         "max_displacement": r.max_displacement,
                         "max_tilt_deg": r.max_tilt_deg, "seconds": r.seconds})
            if limits:
                lc = check_record_loads(rec, walls, load_tol)
                rows[-1].update(limited=lc.limited, over_limit=list(lc.over_boxes),
                                over_limit_tol=list(lc.over_tol_boxes),
                                worst_load_ratio=lc.worst_ratio)
        t = Table(title=f"physics check · {placements}")
        cols = ["bin", "boxes", "first unstable placement", "moved item", "seconds"]
        if limits:
            cols[4:4] = ["limited", "over limit", f"over +{100 * load_tol:g}%"]
        for c in cols:
            t.add_column(c, justify="right")
        for r in rows:
            cells = [str(r["bin"]), str(r["placements"]),
                     "stable" if r["first_unstable"] is None else str(r["first_unstable"]),
                     "-" if r["moved_item"] is None else str(r["moved_item"]),
                     f"{r['seconds']:.2f}"]
            if limits:
                cells[4:4] = [str(r["limited"]), str(len(r["over_limit"])),
                              str(len(r["over_limit_tol"]))]
            t.add_row(*cells)
        _print_table(t)
        stable = sum(r["first_unstable"] is None for r in rows)
        typer.echo(f"{stable} of {len(rows)} bins stable")
        if limits:
            lim = sum(r["limited"] for r in rows)
            over = sum(len(r["over_limit"]) for r in rows)
            tol = sum(len(r["over_limit_tol"]) for r in rows)
            typer.echo(f"{over} of {lim} boxes with a load limit over it in Bullet, {tol} by "
                       f"more than {100 * load_tol:g}%")
        if json_out is not None:
            write_atomic(str(json_out), json.dumps({"bins": rows}, indent=2) + "\n")
    _run(go)


@app.command("audit-stability",
             epilog=_example("bpp3d audit-stability --episodes 5 --samples 100"))
def audit_stability(
    rules: str = typer.Option("heuristic,centroid,stacking_tree,none", "--rules"),
    policy: str = typer.Option("dblf", "--policy"),
    dataset: str = typer.Option("rs", "--dataset"),
    resolution: Optional[int] = typer.Option(None, "--resolution"),
    episodes: int = typer.Option(100, "--episodes", min=1),
    samples: int = typer.Option(2000, "--samples", min=0,
                                help="physics-labelled candidates for the accuracy audit"),
    seed: int = typer.Option(0, "--seed"),
    nonunit: bool = typer.Option(False, "--nonunit", help="non-unit cartons (sides on a 5 cm "
                                 "lattice: --resolution 20 or 100 holds them exactly)"),
    json_out: Optional[Path] = typer.Option(None, "--json"),
    cases_out: Optional[Path] = typer.Option(None, "--cases", help="labelled samples, JSONL"),
):
    """The stability table of section 5.3: each rule's packing and accuracy against PyBullet."""
    def go():
        from rich.console import Console
        from rich.progress import Progress
        from rich.table import Table

        from bpp3d.agents.registry import get_policy
        from bpp3d.audit import run_audit
        from bpp3d.evaluate import write_atomic
        from bpp3d.stability.rules import get_rule

        names = _rule_list(rules)
        if not names:
            raise UserError("--rules is empty")
        for r in names:
            get_rule(r)
        get_policy(policy)
        _out(json_out)
        _out(cases_out)
        ss = _dataset(dataset, resolution, nonunit)
        n = min(episodes, len(ss))
        with Progress(transient=True, console=Console(stderr=True)) as prog:
            task = prog.add_task("audit", total=n * len(names) + samples)
            res = run_audit(names, policy, ss, n, samples, seed,
                            progress=lambda k: prog.advance(task, k))
        res["dataset"] = dataset
        res["nonunit"] = nonunit
        t = Table(title=f"stability audit · {policy} · {dataset} {tuple(res['bin'])} · {n} bins")
        for c in ("rule", "util.", "items", "stable placements", "stable bins",
                  "estimator µs/mask", "agreement", "false stable", "false unstable"):
            t.add_column(c, justify="right")
        for r, d in res["rules"].items():
            a = res.get("accuracy", {}).get(r, {})
            t.add_row(r, f"{100 * d['utilization_mean']:.1f}%", f"{d['items_mean']:.1f}",
                      f"{100 * d['physics_stable_placements']:.2f}%",
                      f"{100 * d['physics_stable_bins']:.1f}%", f"{d['estimator_us_per_eval']:.1f}",
                      f"{100 * a['agreement']:.2f}%" if a else "-",
                      f"{100 * a['false_stable_rate']:.2f}%" if a else "-",
                      f"{100 * a['false_unstable_rate']:.2f}%" if a else "-")
        _print_table(t)
        c = Console()
        c.print(f"physics: {res['physics_ms_per_check']:.1f} ms per placement check"
                + (f", {res['physics_ms_per_label']:.1f} ms per candidate label on "
                   f"{res['accuracy'][names[0]]['samples']} samples" if samples else ""))
        cases = res.pop("cases", [])
        if cases_out is not None:
            write_atomic(str(cases_out), "".join(json.dumps(x) + "\n" for x in cases))
        if json_out is not None:
            write_atomic(str(json_out), json.dumps(res, indent=2) + "\n")
    _run(go)


@app.command(epilog=_example("bpp3d serve --policy bph --port 7755",
                             "it serves until Ctrl-C; bpp3d cell is a client"))
def serve(
    policy: str = typer.Option("bph", "--policy", help="heuristic name, pretrained:NAME or a "
                               ".pt, or a one-step lookahead: MODEL+critic, brf+fits"),
    host: str = typer.Option("127.0.0.1", "--host"),
    port: int = typer.Option(7755, "--port", min=0, max=65535, help="0: any free port"),
    journal: Optional[Path] = typer.Option(None, "--journal", help="SQLite journal: open "
                                           "pallets survive a restart"),
    token: Optional[str] = typer.Option(None, "--token", help="required in every request"),
    stability: str = typer.Option("stacking_tree", "--stability"),
    search: str = typer.Option("mcts", "--search", help="BPP-k requests: mcts | brute | none"),
    simulations: int = typer.Option(100, "--simulations", min=1),
    search_batch: int = typer.Option(8, "--search-batch", min=1,
                                     help="MCTS simulations in lockstep, policy calls batched"),
    time_budget: float = typer.Option(0.0, "--time-budget", min=0.0,
                                      help="MCTS milliseconds per decision (0: none); "
                                      "--simulations still caps the search"),
    virtual_rule: str = typer.Option("same", "--virtual-rule", help="the rule of the "
                                     "search's virtual items: same (as --stability) or tree "
                                     "(the plain stacking tree, no LP rescue; faster)"),
    tol_cm: float = typer.Option(1.0, "--tol-cm", min=0.0, help="pose and size tolerance"),
    support: str = typer.Option("levels", "--support", help="twin: a box top between grid "
                                "levels carries nothing (levels) or carries at the rounded-up "
                                "level (rounded, the paper's grid)"),
    edge_cm: Optional[float] = typer.Option(None, "--edge-cm", min=0.0, help="the stacking "
                                            "tree's hull margin as a length, scaled to each "
                                            "pallet's grid unless the rule sets margin= "
                                            "(default 0.6 cm)"),
    corrections: int = typer.Option(3, "--corrections", min=0, help="corrections issued "
                                    "for a box reported at an unstable pose (0: none)"),
    drift_tolerance_cm: float = typer.Option(0.0, "--drift-tolerance-cm", min=0.0,
                                             help="plan only placements that stay stable "
                                             "for any drift within ± this (stacking_tree "
                                             "drift=, scaled to each pallet's grid; with "
                                             "--corrections 0 also landing=1)"),
    plan_on: str = typer.Option("auto", "--plan-on", help="mask from the fine twin (real "
                                "heights and sizes, ~1 cm) or the grid; auto: fine where it "
                                "is finer than the pallet's cells; lattice: plan on the fine "
                                "twin's ~1 cm lattice, whatever cells the client names"),
):
    """The planning terminal of a robot cell (section 4.1): NDJSON over TCP (docs/protocol.md)."""
    def go():
        import asyncio

        from bpp3d.service.server import (PLAN_ON, PlanningService, is_loopback,
                                          serve as run_serve)

        if not is_loopback(host) and not token:
            raise UserError(f"refusing to listen on non-loopback address {host} without "
                            "--token")
        if search not in ("mcts", "brute", "none"):
            raise UserError(f"unknown search {search!r}; choose mcts, brute or none")
        cfg = None
        if search != "none":
            from bpp3d.search.lookahead import SearchConfig

            cfg = SearchConfig(method=search, simulations=simulations, batch=search_batch,
                               time_budget=time_budget / 1000.0, virtual_rule=virtual_rule)
        if journal is not None and journal.is_dir():
            raise UserError(f"journal {journal} is a directory")
        if support not in ("levels", "rounded"):
            raise UserError(f"unknown --support {support!r}; choose levels or rounded")
        if plan_on not in PLAN_ON:
            raise UserError(f"unknown --plan-on {plan_on!r}; choose {', '.join(PLAN_ON)}")
        from bpp3d.service.server import EDGE_CM

        svc = PlanningService(policy, stability, str(journal) if journal else None, token,
                              cfg, tol_cm, support, EDGE_CM if edge_cm is None else edge_cm,
                              corrections, drift_tolerance_cm, plan_on)
        svc.warm_up()

        def ready(p):
            typer.echo(f"bpp3d planning service on {host}:{p} · policy {policy} · "
                       f"{stability} · {svc.resumed} pallet(s) resumed", err=True)
            typer.echo(f"listening {p}")
            sys.stdout.flush()

        try:
            asyncio.run(run_serve(svc, host, port, ready))
        finally:
            svc.close()
    _run(go)


@app.command(epilog=_example("bpp3d cell --server 127.0.0.1:7755 --episodes 5",
                             "needs bpp3d serve --policy bph --port 7755 running"))
def cell(
    server: str = typer.Option("127.0.0.1:7755", "--server", help="HOST:PORT of bpp3d serve"),
    dataset: str = typer.Option("rs", "--dataset", help="rs | cut1 | cut2"),
    episodes: int = typer.Option(20, "--episodes", min=1),
    bin_cm: float = typer.Option(100.0, "--bin-cm", help="pallet side (a cube)"),
    cell_cm: Optional[float] = typer.Option(None, "--cell-cm", help="planning grid cell; "
                                            "default: the server policy's grid, else bin/10"),
    lookahead: int = typer.Option(1, "--lookahead", min=1, help="boxes the camera sees"),
    drift_cm: float = typer.Option(0.0, "--drift-cm", min=0.0),
    drift_prob: float = typer.Option(0.0, "--drift-prob", min=0.0, max=1.0),
    nonunit: bool = typer.Option(False, "--nonunit", help="the non-unit item set (5.4)"),
    seed: int = typer.Option(0, "--seed"),
    entrance: str = typer.Option("+x", "--entrance", help="side the arm enters: ±x, ±y"),
    physics: bool = typer.Option(True, "--physics/--no-physics",
                                 help="Bullet check of every finished pallet"),
    corrections: int = typer.Option(3, "--corrections", min=0,
                                    help="re-placements a box may get when the service "
                                    "answers its pose with a correction (0: none)"),
    slide: bool = typer.Option(False, "--slide/--no-slide",
                               help="the arm slides each box to contact towards -x, -y"),
    pallets: int = typer.Option(1, "--pallets", min=1, help="open pallets: with 2 or more, "
                                "one stream of --stream boxes fills them, the service "
                                "choosing the pallet (plan with pallets)"),
    stream: int = typer.Option(1000, "--stream", min=1, help="boxes of the stream, with "
                               "--pallets 2 or more"),
    pallet_choice: str = typer.Option("first_fit", "--pallet-choice",
                                      help="first_fit | best_fit, with --pallets 2 or more"),
    save_placements: Optional[Path] = typer.Option(
        None, "--save-placements", help="finished pallets, real poses in cm (JSONL)"),
    token: Optional[str] = typer.Option(None, "--token"),
    json_out: Optional[Path] = typer.Option(None, "--json"),
):
    """A simulated cell: detection and robot terminals packing through a planning service."""
    def go():
        from bpp3d.core import datasets
        from bpp3d.env.reward import ENTRANCES
        from bpp3d.service.cell import CellConfig, run_cell
        from bpp3d.service.client import ServiceClient, ServiceError, parse_address

        if dataset not in datasets.KINDS:
            raise UserError(f"unknown dataset {dataset!r}; choose from {', '.join(datasets.KINDS)}")
        if entrance not in ENTRANCES:
            raise UserError(f"unknown entrance {entrance!r}; choose from {', '.join(ENTRANCES)}")
        if bin_cm <= 0 or (cell_cm is not None and cell_cm <= 0):
            raise UserError("--bin-cm and --cell-cm must be > 0")
        _out(json_out)
        _out(save_placements)
        host, port = parse_address(server)
        cfg = CellConfig(dataset, episodes, bin_cm, cell_cm, lookahead, drift_cm, drift_prob,
                         nonunit, seed, entrance, physics, corrections, slide)
        if pallets > 1:
            return _cell_pallets(cfg, host, port, token, pallets, stream, pallet_choice,
                                 json_out, save_placements)
        with ServiceClient(host, port, token) as c:
            try:
                res = run_cell(c, cfg, record=save_placements is not None,
                               progress=lambda ep: typer.echo(
                    f"  {100 * ep['utilization']:.1f}% · {ep['items']} items · "
                    f"{ep['collisions']} collisions · {ep['corrections']} corrections · "
                    f"stable {ep['stable']}", err=True))
            except ServiceError as e:
                raise UserError(f"planning service: {e}") from None
        lat, err = res["latency_ms"], res["size_error_cm"]
        parts = [f"{episodes} pallets: utilization {100 * res['utilization_mean']:.1f}%",
                 f"{res['items_mean']:.1f} items",
                 f"collision rate {100 * res['collision_rate']:.1f}%",
                 "physics-stable pallets " + (f"{100 * res['physics_stable_bins']:.0f}%"
                                              if physics else "n/a"),
                 (f"latency median {lat['median']:.1f} ms, p99 {lat['p99']:.1f} ms"
                  if lat["median"] is not None else "no decisions"),
                 f"size error {err['mean']:.2f} cm mean, {err['max']:.2f} max",
                 f"{res['corrections_per_pallet']:.2f} corrections per pallet",
                 f"{res['rejected_reports']} pose report(s) refused"]
        typer.echo(" · ".join(parts))
        _cell_files(res, save_placements, json_out)
    _run(go)


def _cell_pallets(cfg, host, port, token, pallets, stream, choice, json_out,
                  save_placements) -> None:
    """``bpp3d cell --pallets N`` (N ≥ 2): one stream, N open pallets, the service choosing."""
    from bpp3d.service.cell import run_cell_pallets
    from bpp3d.service.client import ServiceClient, ServiceError

    if choice not in ("first_fit", "best_fit"):
        raise UserError(f"unknown --pallet-choice {choice!r}; choose first_fit or best_fit")
    with ServiceClient(host, port, token) as c:
        try:
            res = run_cell_pallets(c, cfg, pallets, stream, choice,
                                   record=save_placements is not None,
                                   progress=lambda ep: typer.echo(
                f"  closed: {100 * ep['utilization']:.1f}% · {ep['items']} items · "
                f"{ep['corrections']} corrections · stable {ep['stable']}", err=True))
        except ServiceError as e:
            raise UserError(f"planning service: {e}") from None
    lat = res["latency_ms"]
    parts = [f"{stream} boxes on {pallets} open pallets: {res['pallets_used']} used, bound "
             f"{res['lower_bound']} ({res['ratio']:.3f}×)",
             f"utilization {100 * res['utilization_mean']:.1f}% ± "
             f"{100 * res['utilization_se']:.1f}",
             "physics-stable pallets " + (f"{100 * res['physics_stable_pallets']:.0f}%"
                                          if res["physics_stable_pallets"] is not None
                                          else "n/a"),
             (f"latency median {lat['median']:.1f} ms, p99 {lat['p99']:.1f} ms"
              if lat["median"] is not None else "no decisions"),
             f"{res['corrections_per_pallet']:.2f} corrections per pallet",
             f"{res['unplaced']} box(es) unplaced",
             f"{res['rejected_reports']} pose report(s) refused"]
    typer.echo(" · ".join(parts))
    _cell_files(res, save_placements, json_out)


def _cell_files(res: dict, save_placements, json_out) -> None:
    """A cell run's placements (JSONL, one finished pallet a line) and JSON report."""
    from bpp3d.io import write_text_atomic

    recs = res.pop("placements", None)
    if save_placements is not None:
        write_text_atomic(save_placements, "".join(json.dumps(r) + "\n" for r in recs))
    if json_out is not None:
        write_text_atomic(json_out, json.dumps(res, indent=1))


@app.command("app",
             epilog=_example("bpp3d app --port 8000 --db games.db",
                             "needs the app extra: pip install 'bpp3d[app]'"))
def web_app(
    host: str = typer.Option("127.0.0.1", "--host"),
    port: int = typer.Option(8000, "--port", min=1, max=65535),
    db: Path = typer.Option(Path("bpp3d-games.db"), "--db", help="SQLite file of the games"),
    service: Optional[str] = typer.Option(None, "--service",
                                          help="HOST:PORT of bpp3d serve, for live pallets"),
):
    """The web viewer, the human-vs-AI packing game and its statistics."""
    def go():
        try:
            from bpp3d.app.server import run
        except ImportError as e:
            raise UserError(f"the app needs its extra: pip install 'bpp3d[app]' ({e.name})")
        if db.is_dir():
            raise UserError(f"--db {db} is a directory")
        typer.echo(f"bpp3d app on http://{host}:{port}/ (games in {db})", err=True)
        run(host, port, str(db), service)
    _run(go)


@app.command(epilog=_example("bpp3d render p.jsonl --index 0 -o bin.png", _PLACEMENTS))
def render(
    placements: Path = typer.Argument(..., help="a --save-placements JSONL file"),
    index: int = typer.Option(0, "--index", min=0, help="which bin (0-based)"),
    out: Path = typer.Option(..., "-o", "--out", help="PNG file to write"),
):
    """A static picture of a packed bin (matplotlib), for reports."""
    def go():
        from bpp3d.env.viewer import save_png
        from bpp3d.stability.physics import load_placements_jsonl

        _out(out)
        if not placements.is_file():
            raise UserError(f"no file {placements}")
        recs = load_placements_jsonl(placements)
        if index >= len(recs):
            raise UserError(f"{placements} has {len(recs)} bin(s); --index {index} is past them")
        r = recs[index]
        u = r.get("utilization")
        title = f"bin {index}: {len(r['placements'])} items" + (
            f", {100 * u:.1f}%" if isinstance(u, (int, float)) else "")
        save_png(r["bin"], r["placements"], out, title=title)
        typer.echo(f"wrote {out}")
    _run(go)


@app.command(epilog=_example("bpp3d demo --episodes 10 --out out"))
def demo(
    episodes: int = typer.Option(50, "--episodes", min=1),
    out: Path = typer.Option(Path("out"), "--out", help="folder for the picture"),
):
    """Pack RS sequences with the best available policy and with dblf; draw a bin."""
    def go():
        from bpp3d.demo import run_demo

        run_demo(episodes, out)
    _run(go)


def main() -> None:
    """Entry point: usage errors too become one line on stderr and exit code 2."""
    from typer.exceptions import Abort, Exit, TyperException

    try:
        rc = app(standalone_mode=False)
    except Abort:
        typer.echo("error: aborted", err=True)
        sys.exit(2)
    except TyperException as e:
        if type(e).__name__ == "NoArgsIsHelpError":  # plain `bpp3d`: the help, as click
            typer.echo(e.format_message())         # shows it (typer's click is vendored)
            sys.exit(2)
        msg = e.format_message().strip().splitlines()
        typer.echo(f"error: {msg[0] if msg else type(e).__name__} (see --help)", err=True)
        sys.exit(2)
    except Exit as e:
        sys.exit(e.exit_code)
    sys.exit(rc if isinstance(rc, int) else 0)


if __name__ == "__main__":
    main()
