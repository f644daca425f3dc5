"""Run every benchmark script: `python -m benchmarks [--quick | --smoke] [--only NAME,...] [--write DIR]`.

Each script in this folder (every `*.py` not starting with `_`) runs in its own
process, one after the other (they time themselves; running them side by side on
a shared machine would spoil the timings), with the sizes of the chosen mode:

- full (default): each script's own defaults, the sizes quoted in the README (long:
  Example 2 at d = 200 alone takes minutes);
- `--quick`: the smallest sizes that still show each table's point (a few minutes on
  2 cores);
- `--smoke`: the tiniest sizes, one repeat where there is a choice (for the tests).

Everything is printed as it comes: a header with the date, machine and versions,
then each script's output (its own machine line and markdown tables) under a
heading. The exit status is the number of scripts that failed.

`--write DIR` (the docs use `--write docs/results`) also writes, for each script
that ran, `DIR/<script>.md`: a header (the command, the mode, the date, the machine,
the versions, the load, the wall time) and then what the script printed (its
markdown tables as tables, the rest verbatim). Each page is regenerated whole; a
script skipped in this mode keeps the page of the last run that ran it (or gets a
placeholder saying how to make one). `DIR/index.md` lists every page with the mode
and date that made it. The pages are generated, never edited by hand.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import cpu_model, load, machine, versions  # noqa: E402

# Arguments per script and mode; a script not listed runs with its defaults in full
# mode and is skipped (and says so) in the others.
MODES: dict[str, dict[str, list[str]]] = {
    "paper_table": {
        "quick": ["--extra-degrees", "", "--mc-samples", "1000000"],
        "smoke": ["--problems", "illustrative", "--degrees", "20", "--mc-samples", "10000"],
    },
    "bench_certificates": {
        "quick": ["--degrees", "20,88,200", "--sos-degrees", "10,20,40"],
        "smoke": ["--degrees", "20", "--sos-degrees", "10"],
    },
    "bench_model": {
        "quick": ["--degrees", "20,40", "--batches", "1,1000"],
        "smoke": ["--degrees", "20", "--batches", "1", "--noise", "uniform", "--method", "paper",
                  "--online-degree", "12", "--online-batches", "8", "--chunks", "4"],
    },
    "bench_tightness": {
        "quick": ["--degree", "20", "--quick"],
    },
    "bench_workspace": {
        "quick": ["--degree", "20", "--quick", "--noise", "uniform,belief"],
        # Degree 12: shipped, so the per-state model is built from the pack (at 6 it fitted
        # its grid: 42 of the smoke run's 135 s).
        "smoke": ["--degree", "12", "--quick", "--noise", "belief", "--kinds", "RiskModel,TiledModel,LocalModel"],
    },
    "bench_coupled": {
        "quick": ["--degrees", "48", "--batches", "1,100"],
        "smoke": ["--degrees", "6", "--batches", "1", "--mc-samples", "10000", "--check-samples", "10000", "--old-max-degree", "0"],
    },
    "bench_default": {
        "quick": ["--degree", "20", "--quick", "--cases", "disk-uniform,disk-belief-corr,example1", "--no-pack-cases", ""],
    },
    # The closed-loop study: 1,000 + 1,000 + 1,000 + 200 episodes in full (about 40 min on
    # 2 cores); not in the smoke run (tests/test_mpc.py runs its parts).
    "bench_mpc": {
        "quick": ["--episodes", "100", "--mppi-episodes", "20"],
    },
    "bench_multivariate": {
        "quick": ["--example1", "4,6,8", "--example2", "6"],
        "smoke": ["--example1", "4", "--example2", ""],
    },
}


def scripts() -> list[str]:
    """The benchmark scripts, known ones first in a fixed order."""
    found = sorted(p.stem for p in HERE.glob("*.py") if not p.name.startswith("_"))
    return [s for s in MODES if s in found] + [s for s in found if s not in MODES]


MODE_NOTE = {
    "full": "full sizes (each script's own defaults)",
    "quick": "`--quick` sizes: the smallest that still show each table's point, not the full-size figures",
    "smoke": "`--smoke` sizes: the tiniest, for the tests; the tables show their shape, not the full-size figures",
}
MARK = re.compile(r"<!-- momrisk-benchmarks script=(\S+) mode=(\S+) date=(\S+ \S+) status=(\S+) -->")


def as_markdown(text: str) -> str:
    """A script's output as a page: markdown tables and headings as they are, the rest in `text` blocks."""
    out, plain = [], []

    def flush():
        while plain and not plain[-1].strip():
            plain.pop()
        if plain:
            out.extend(["", "```text", *plain, "```", ""])
        plain.clear()

    in_table = False
    for line in text.splitlines():
        table_line = line.startswith("|") and line.rstrip().endswith("|")
        heading = line.startswith("#")
        if table_line or heading:
            flush()
            if table_line and not in_table:
                out.append("")
            # A script's own headings sit under the page's "## Output".
            out.append("##" + line.rstrip() if heading else line.rstrip())
            in_table = table_line
            if not table_line:
                out.append("")
        else:
            if in_table:
                out.append("")
                in_table = False
            if line.strip() or plain:
                plain.append(line.rstrip())
    flush()
    return re.sub(r"\n{3,}", "\n\n", "\n".join(out)).strip() + "\n"


def write_page(directory: Path, script: str, regenerate: str, command: str, mode: str, date: str, wall: float,
               rc: int, start_load: str, stdout: str) -> None:
    """`directory/<script>.md`: the header and the script's output, regenerated whole."""
    status = "ok" if rc == 0 else f"failed({rc})"
    script_doc = _first_line(HERE / f"{script}.py")
    header = [
        f"<!-- momrisk-benchmarks script={script} mode={mode} date={date} status={status} -->",
        "<!-- Generated by `python -m benchmarks --write`: regenerated whole, do not edit. -->",
        "",
        f"# {script}",
        "",
        script_doc,
        "",
        "| | |",
        "|---|---|",
        f"| regenerate | `{regenerate}` |",
        f"| script run | `{command}` |",
        f"| mode | {MODE_NOTE[mode]} |",
        f"| date | {date} UTC |",
        f"| machine | {platform.platform()}; {cpu_model()}; {os.cpu_count()} cores; Python {platform.python_version()} |",
        f"| versions | {versions()} |",
        f"| load average at start | {start_load} |",
        f"| wall time | {wall:.1f} s, exit status {rc} |",
        "",
        "## Output",
        "",
    ]
    (directory / f"{script}.md").write_text("\n".join(header) + "\n" + as_markdown(stdout))


def _first_line(path: Path) -> str:
    """The first line of a script's docstring (what it measures)."""
    text = path.read_text()
    m = re.search(r'^"""(.*?)$', text, re.M)
    return m.group(1).strip().rstrip('"') if m else ""


def write_placeholder(directory: Path, script: str, mode: str) -> None:
    """A page for a script no run has written yet: how to make it."""
    (directory / f"{script}.md").write_text(
        f"<!-- momrisk-benchmarks script={script} mode=none date=never - status=not-run -->\n"
        "<!-- Generated by `python -m benchmarks --write`: regenerated whole, do not edit. -->\n\n"
        f"# {script}\n\n{_first_line(HERE / f'{script}.py')}\n\n"
        f"Not generated yet: the script has no {mode} sizes. Make this page with\n"
        f"`python -m benchmarks --only {script} --write {directory.as_posix()}` (full sizes).\n"
    )


def write_index(directory: Path) -> None:
    """`directory/index.md`: every page there, with the mode and date that made it."""
    rows = []
    for page in sorted(directory.glob("*.md")):
        if page.name == "index.md":
            continue
        m = MARK.search(page.read_text())
        if not m:
            continue
        script, mode, date, status = m.groups()
        title = _first_line(HERE / f"{script}.py") if (HERE / f"{script}.py").exists() else ""
        made = "not generated yet" if mode == "none" else f"{mode} sizes, {date} UTC" + ("" if status == "ok" else f", {status}")
        rows.append(f"| [{script}]({page.name}) | {title} | {made} |")
    (directory / "index.md").write_text(
        "<!-- Generated by `python -m benchmarks --write`: regenerated whole, do not edit. -->\n\n"
        "# Results\n\n"
        "Each page is one benchmark script's output, written by `python -m benchmarks --write "
        f"{directory.as_posix()}` with the command, the sizes (full, `--quick` or `--smoke`), the date, "
        "the machine and the versions that made it. Nothing here is typed by hand: rerun the command "
        "to refresh it (`--only NAME` for one page). What each script measures: "
        "`benchmarks/README.md` in the repository.\n\n"
        "| page | what it measures | made with |\n|---|---|---|\n" + "\n".join(rows) + "\n"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_const", const="quick", dest="mode", help="the smallest sizes (minutes)")
    mode.add_argument("--smoke", action="store_const", const="smoke", dest="mode", help="the tiniest sizes (tests)")
    parser.add_argument("--only", default="", help="comma-separated script names (default: all)")
    parser.add_argument("--write", metavar="DIR", default=None,
                        help="also write DIR/<script>.md for each script and DIR/index.md (e.g. docs/results)")
    args = parser.parse_args(argv)
    selected = [s for s in args.only.split(",") if s] or scripts()
    unknown = sorted(set(selected) - set(scripts()))
    if unknown:
        parser.error(f"no benchmark script named {unknown}; there are {scripts()}")
    name = args.mode or "full"
    print(f"# Benchmarks ({name} sizes), {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC\n")
    print(f"machine: {machine()}")
    print(f"load average at start: {load()}\n", flush=True)
    out_dir = Path(args.write) if args.write else None
    if out_dir:
        out_dir.mkdir(parents=True, exist_ok=True)
    failed = []
    for script in selected:
        extra = MODES.get(script, {}).get(args.mode, []) if args.mode else []
        if args.mode and args.mode not in MODES.get(script, {}):
            print(f"## {script}\n\nskipped: no {args.mode} sizes listed in benchmarks/__main__.py\n", flush=True)
            if out_dir and not (out_dir / f"{script}.md").exists():
                write_placeholder(out_dir, script, args.mode)
            continue
        command = f"python benchmarks/{script}.py {' '.join(repr(a) if not a or ' ' in a else a for a in extra)}".rstrip()
        print(f"## {script}\n\n`{command}`\n", flush=True)
        date = f"{datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M}"
        start_load = load()
        start = time.perf_counter()
        argv_ = [sys.executable, str(HERE / f"{script}.py"), *extra]
        if out_dir:
            # Tee: the output goes to the console as it comes and into the page.
            proc = subprocess.Popen(argv_, cwd=HERE.parent, stdout=subprocess.PIPE, text=True, bufsize=1)
            captured = []
            for line in proc.stdout:
                sys.stdout.write(line)
                sys.stdout.flush()
                captured.append(line)
            rc = proc.wait()
        else:
            rc = subprocess.call(argv_, cwd=HERE.parent)
        wall = time.perf_counter() - start
        print(f"\n({script}: {wall:.1f} s, exit status {rc})\n", flush=True)
        if out_dir:
            flags = " ".join(f for f in (f"--{args.mode}" if args.mode else "", f"--only {script}") if f)
            write_page(out_dir, script, f"python -m benchmarks {flags} --write {out_dir.as_posix()}", command,
                       name, date, wall, rc, start_load, "".join(captured))
        if rc:
            failed.append(script)
    if out_dir:
        write_index(out_dir)
    print(f"load average at end: {load()}")
    if failed:
        print(f"failed: {', '.join(failed)}")
    return len(failed)


if __name__ == "__main__":
    sys.exit(main())
