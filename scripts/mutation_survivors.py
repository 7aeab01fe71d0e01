"""Re-run a mutation run's survivors against the tests as they are now, one mutant at a time.

    .venv/bin/python scripts/mutation_survivors.py NAME [--list]

After ``make mutation MODULES=NAME`` (results in ``runs/mutation/NAME.sqlite``) and new tests written for its
survivors: each surviving mutant's diff is applied to a fresh clone of HEAD (as ``scripts/mutation.sh`` makes
one), the config's test command is run, and the file is restored. Prints the tool's score, how many survivors
the current tests now kill, the resulting score, and the mutants still surviving (line and changed text) to
sort into "equivalent" and "worth a test". ``--list`` only lists the survivors.
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import sqlite3
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def survivors(database: Path) -> tuple[int, list[tuple[str, str]]]:
    """The run's mutant count (those run: a sampled or line-filtered run's skipped ones do not count) and its
    survivors as ``(job_id, diff)``."""
    with sqlite3.connect(database) as connection:
        total = connection.execute("select count(*) from work_items").fetchone()[0]
        done = connection.execute("select count(*) from work_results").fetchone()[0]
        if done < total:
            raise SystemExit(f"error: {database} holds {done} of {total} results: the run has not finished")
        total -= connection.execute("select count(*) from work_results where worker_outcome = 'SKIPPED'").fetchone()[0]
        rows = connection.execute(
            "select job_id, diff from work_results where test_outcome = 'SURVIVED' order by job_id"
        ).fetchall()
    return total, [(job, diff.split("--- mutation diff ---\n", 1)[-1]) for job, diff in rows]


def changed_line(diff: str) -> str:
    """``line N: new text`` of a one-line mutant's diff."""
    hunk = re.search(r"@@ -(\d+)", diff)
    start = int(hunk.group(1)) if hunk else 0
    offset = 0
    for line in diff.splitlines()[3:]:
        if line.startswith("+"):
            return f"line {start + offset}: {line[1:].strip()}"
        if not line.startswith("-"):
            offset += 1
    return diff.strip().splitlines()[-1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", help="a benchmarks/mutation/NAME.toml that `make mutation MODULES=NAME` has run")
    parser.add_argument("--list", action="store_true", help="list the survivors without re-running them")
    parser.add_argument("--jobs", nargs="+", metavar="PREFIX", help="re-run only the survivors with these job ids")
    args = parser.parse_args(argv)
    database = Path(os.environ.get("MUTATION_WORK", ROOT / "runs" / "mutation")) / f"{args.name}.sqlite"
    if not database.is_file():
        print(f"error: {database} does not exist; run `make mutation MODULES={args.name}` first", file=sys.stderr)
        return 2
    config = tomllib.loads((ROOT / "benchmarks" / "mutation" / f"{args.name}.toml").read_text())["cosmic-ray"]
    total, alive = survivors(database)
    if args.jobs:
        alive = [(job, diff) for job, diff in alive if job.startswith(tuple(args.jobs))]
    print(
        f"{args.name}: {total} mutants, {total - len(alive)} killed by the tool's run "
        f"({(total - len(alive)) / total:.1%})"
    )
    if args.list:
        for job, diff in alive:
            print(f"  {job[:8]} {changed_line(diff)}")
        return 0
    command = shlex.split(config["test-command"].replace(".venv/bin/python", str(ROOT / ".venv" / "bin" / "python")))
    still = []
    with tempfile.TemporaryDirectory() as scratch:
        clone = Path(scratch) / "src"
        subprocess.run(["git", "clone", "--quiet", str(ROOT), str(clone)], check=True)
        for folder in ("models", "datasets", "trainers", "export", "configs"):
            (clone / "greenhouse_vision" / folder).symlink_to(f"../{folder}")
        target = clone / config["module-path"]
        original = target.read_text()
        for index, (job, diff) in enumerate(alive, 1):
            applied = subprocess.run(["patch", "-p1", "--quiet"], input=diff, text=True, cwd=clone, capture_output=True)
            if applied.returncode != 0:
                target.write_text(original)
                still.append((job, diff, "diff no longer applies"))
                continue
            try:
                result = subprocess.run(command, cwd=clone, capture_output=True, timeout=float(config["timeout"]) * 3)
                killed = result.returncode != 0
            except subprocess.TimeoutExpired:
                killed = True  # as cosmic-ray counts a timeout
            finally:
                target.write_text(original)
            if not killed:
                still.append((job, diff, ""))
            print(f"\r  {index}/{len(alive)} re-run, {index - len(still)} now killed", end="", flush=True)
    print()
    killed_now = len(alive) - len(still)
    if args.jobs:  # a selection: no score for the whole run
        print(f"now killed: {killed_now} of the {len(alive)} survivors selected")
        for job, diff, note in still:
            print(f"  {job[:8]} {changed_line(diff)}{'  (' + note + ')' if note else ''}")
        return 0
    print(
        f"now killed: {killed_now} of {len(alive)} survivors → {total - len(still)} / {total} = "
        f"{(total - len(still)) / total:.1%}"
    )
    for job, diff, note in still:
        print(f"  {job[:8]} {changed_line(diff)}{'  (' + note + ')' if note else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
