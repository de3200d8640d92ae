"""``python -m metafly.sweep EXPERIMENT``: an experiment's runs as Ray tasks.

Every run of a sweepable experiment (learner × config × seed) is a pure
function of (experiment, options, run index): the task rebuilds its inputs
(expert demonstrations, learner configuration) from those alone and returns
its learning curve as exact text. Ray schedules the tasks (locally with
``ray.init()`` by default, or on an existing cluster with ``--address``),
retries failed ones, and the driver merges the curves in plan order into
the same CSV and PNG files ``metafly experiment EXPERIMENT`` writes — the
same bytes, because the serial command runs the very same plan/run/merge
functions. A run that still fails after its retries is reported by name,
the others are merged, and the exit status is 1.

``--compare-serial DIR`` also runs the experiment serially in this process
into DIR, prints both wall times and checks that every CSV is identical.
"""

from __future__ import annotations

import argparse
import filecmp
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

from metafly import _metafly


@dataclass(frozen=True)
class SweepOptions:
    """The experiment options every task receives (paths absolute, so that
    workers started elsewhere find the same files)."""

    quick: bool
    seeds: Optional[int]
    out_dir: str
    expert: str
    policy: Optional[str]
    threads: int

    def args(self) -> dict[str, Any]:
        return {
            "quick": self.quick,
            "seeds": self.seeds,
            "out_dir": self.out_dir,
            "expert": self.expert,
            "policy": self.policy,
            "threads": self.threads,
        }


def run_task(name: str, index: int, options: SweepOptions, fail: Optional[str]) -> str:
    """One run, as a Ray task executes it. ``fail`` is the fault-injection
    hook of ``--inject-failure`` (tests of retries and failure reports): a
    comma-separated list of ``LABEL`` (that run fails on every attempt) and
    ``LABEL:once`` (only its first attempt fails; a marker file in the
    output directory remembers the attempt)."""
    if fail:
        plan = _metafly.experiment_plan(name, **options.args())
        label = plan[index][1]
        for item in fail.split(","):
            target, _, mode = item.partition(":")
            if label != target:
                continue
            marker = Path(options.out_dir) / f".injected-failure-{index}"
            if mode != "once" or not marker.exists():
                marker.touch()
                raise RuntimeError(f"injected failure in run {label!r}")
    return _metafly.experiment_run(name, index, **options.args())


def _label(spec: tuple[int, str, int]) -> str:
    index, label, seed = spec
    return f"#{index} {label} seed {seed}"


def sweep(
    name: str,
    options: SweepOptions,
    *,
    address: Optional[str] = None,
    workers: Optional[int] = None,
    retries: int = 2,
    fail: Optional[str] = None,
    log: Any = print,
) -> tuple[dict[str, Any], list[str], float]:
    """Runs experiment ``name`` as Ray tasks and merges the results.
    Returns (report, names of runs that failed, wall seconds)."""
    import ray

    t0 = time.perf_counter()
    plan = _metafly.experiment_plan(name, **options.args())
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=options.threads, max_retries=retries, retry_exceptions=True)(
            run_task
        )
        pending = {remote.remote(name, i, options, fail): plan[i] for i in range(len(plan))}
        log(f"{name}: {len(plan)} runs as Ray tasks ({ray.cluster_resources().get('CPU', 0):.0f} CPUs)")
        records: dict[int, str] = {}
        failed: list[str] = []
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                spec = pending.pop(ref)
                try:
                    records[spec[0]] = ray.get(ref)
                    status = "done"
                except Exception as e:  # noqa: BLE001 - every task failure is reported
                    failed.append(_label(spec))
                    status = f"FAILED after {retries} retries: {type(e).__name__}: {str(e).splitlines()[-1] if str(e) else ''}"
                done = len(records) + len(failed)
                log(f"[{done}/{len(plan)}] {time.perf_counter() - t0:7.1f} s  {_label(spec)}: {status}")
    finally:
        if started_here:
            ray.shutdown()
    report = _metafly.experiment_merge(
        name, [records[i] for i in sorted(records)], **options.args()
    )
    return report, failed, time.perf_counter() - t0


def _print_report(report: dict[str, Any]) -> None:
    for line in report["lines"]:
        print(line)
    for f in report["files"]:
        print(f"wrote {f}")
    for what, passed in report["checks"]:
        print(f"[{'ok' if passed else 'FAILED'}] {what}")


def compare_dirs(a: Path, b: Path) -> list[str]:
    """CSV files of ``a`` that are missing from ``b`` or differ."""
    bad = []
    for f in sorted(a.glob("*.csv")):
        g = b / f.name
        if not g.exists() or not filecmp.cmp(f, g, shallow=False):
            bad.append(f.name)
    return bad


def main(argv: Optional[list[str]] = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m metafly.sweep",
        description="Run an experiment's runs as Ray tasks and merge them into "
        "the CSV/PNG files `metafly experiment` writes.",
    )
    p.add_argument("experiment", help="experiment name: " + ", ".join(_metafly.sweepable()))
    p.add_argument("--quick", action="store_true", help="tiny budgets (as `metafly experiment --quick`)")
    p.add_argument("--seeds", type=int, default=None, help="seeds per configuration")
    p.add_argument("--out", default=None, help="output directory (default docs/results, or target/experiments-quick with --quick)")
    p.add_argument("--expert", default="policies/expert.json", help="the expert policy file")
    p.add_argument("--policy", default="policies/meta-default.json", help="Fig. 9's well-trained policy")
    p.add_argument("--threads", type=int, default=1, help="env threads (and Ray CPUs) per run")
    p.add_argument("--address", default=None, help="address of an existing Ray cluster (default: start a local one)")
    p.add_argument("--workers", type=int, default=None, help="CPUs of the local Ray (default: all)")
    p.add_argument("--retries", type=int, default=2, help="retries of a failed task")
    p.add_argument("--compare-serial", metavar="DIR", default=None, help="also run serially into DIR, print both wall times, compare the CSVs")
    p.add_argument("--inject-failure", metavar="LABEL[:once]", default=None, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.experiment not in _metafly.sweepable():
        p.error(f"experiment {a.experiment!r} cannot be swept run by run (sweepable: {', '.join(_metafly.sweepable())})")
    out = Path(a.out or ("target/experiments-quick" if a.quick else "docs/results")).resolve()
    out.mkdir(parents=True, exist_ok=True)
    options = SweepOptions(
        quick=a.quick,
        seeds=a.seeds,
        out_dir=str(out),
        expert=str(Path(a.expert).resolve()),
        policy=str(Path(a.policy).resolve()) if a.policy else None,
        threads=a.threads,
    )
    try:
        report, failed, wall = sweep(
            a.experiment,
            options,
            address=a.address,
            workers=a.workers,
            retries=a.retries,
            fail=a.inject_failure,
            log=lambda s: print(s, file=sys.stderr, flush=True),
        )
    except (RuntimeError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"## {a.experiment} on Ray ({wall:.1f} s{', quick' if a.quick else ''})")
    _print_report(report)
    status = 0
    if failed:
        print(f"{len(failed)} run(s) failed and are missing from the merge: {', '.join(failed)}")
        status = 1
    if a.compare_serial:
        serial_dir = Path(a.compare_serial).resolve()
        serial_dir.mkdir(parents=True, exist_ok=True)
        s_opts = SweepOptions(**{**options.args(), "out_dir": str(serial_dir)})
        t0 = time.perf_counter()
        _metafly.experiment_serial(a.experiment, **s_opts.args())
        serial = time.perf_counter() - t0
        diff = compare_dirs(serial_dir, out)
        print(f"wall time: Ray sweep {wall:.1f} s, serial {serial:.1f} s")
        if diff:
            print(f"CSV files differ from the serial run: {', '.join(diff)}")
            status = 1
        else:
            n = len(list(serial_dir.glob("*.csv")))
            print(f"all {n} CSV files identical to the serial run")
    return status


if __name__ == "__main__":
    sys.exit(main())
