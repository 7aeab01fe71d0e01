"""Keep a seeded random sample of a cosmic-ray session's pending mutants; mark the rest skipped.

    python scripts/mutation_sample.py SESSION.sqlite COUNT [--seed 0]
    python scripts/mutation_sample.py SESSION.sqlite --report

For modules with thousands of mutants (the fitter, the quadric ops) a uniform sample of a few hundred estimates
the mutation score to a few percent (`scripts/mutation.sh` prints the binomial 95 % interval with
``MUTATION_SAMPLE=COUNT``); the skipped mutants are not run and not counted (``cr-report`` lists them as skipped).
"""

from __future__ import annotations

import argparse
import math
import random
import sqlite3

from cosmic_ray.work_db import WorkDB, use_db
from cosmic_ray.work_item import WorkerOutcome, WorkResult


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("session")
    parser.add_argument("count", type=int, nargs="?")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--report", action="store_true", help="the score so far with its 95 %% interval")
    args = parser.parse_args(argv)
    if args.report:
        print(report(args.session))
        return 0
    if args.count is None:
        parser.error("give COUNT, or --report")
    with use_db(args.session, WorkDB.Mode.open) as db:
        pending = sorted(item.job_id for item in db.pending_work_items)
        keep = set(random.Random(args.seed).sample(pending, min(args.count, len(pending))))
        skipped = [job for job in pending if job not in keep]
        if skipped:
            db.set_multiple_results(
                skipped, WorkResult(output="Filtered by mutation_sample.py", worker_outcome=WorkerOutcome.SKIPPED)
            )
    print(f"{args.session}: {len(keep)} of {len(pending)} pending mutants kept (seed {args.seed})")
    return 0


def wilson(killed: int, total: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % by default)."""
    if total == 0:
        return 0.0, 1.0
    p = killed / total
    centre = (p + z * z / (2 * total)) / (1 + z * z / total)
    half = z * math.sqrt(p * (1 - p) / total + z * z / (4 * total * total)) / (1 + z * z / total)
    return centre - half, centre + half


def report(session: str) -> str:
    """Killed / survived / skipped counts of a session and the score's 95 % interval over the mutants run."""
    with sqlite3.connect(session) as db:
        rows = db.execute("SELECT worker_outcome, test_outcome FROM work_results").fetchall()
        total_jobs = db.execute("SELECT COUNT(*) FROM work_items").fetchone()[0]
    killed = sum(1 for _, test in rows if test in ("KILLED", "INCOMPETENT"))
    survived = sum(1 for _, test in rows if test == "SURVIVED")
    skipped = sum(1 for worker, _ in rows if worker == "SKIPPED")
    run = killed + survived
    low, high = wilson(killed, run)
    pending = total_jobs - len(rows)
    return (
        f"{session}: {total_jobs} mutants, {skipped} skipped, {pending} pending; of {run} run {killed} killed, "
        f"{survived} survived: {100 * killed / max(run, 1):.1f} % (95 % interval {100 * low:.1f}–{100 * high:.1f} %)"
    )


if __name__ == "__main__":
    raise SystemExit(main())
