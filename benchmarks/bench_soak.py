"""Memory over a long closed-loop run: the resident memory of a `vmnbench closed-loop` and its
worker processes, sampled while it drives, against the episodes finished so far.

    .venv/bin/python benchmarks/bench_soak.py --out RUN [--every 10] -- \\
        --config configs/default.toml --map-source gt --episodes 500 --seed 4100000 --workers 2

Everything after ``--`` is passed to ``vmnbench closed-loop`` (``--out RUN`` is added). The
samples go to RUN/soak.csv (seconds, episodes done, total RSS in MiB, the largest process's
RSS in MiB, processes); the summary compares the RSS after warm-up (the first tenth of the
episodes) with the RSS at the end. Linux only: it reads /proc.
"""
from __future__ import annotations

import argparse
import csv
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

WARM_UP_FRACTION = 0.1   # the first tenth of the episodes fills caches and imports lazily
PAGE_MIB = os.sysconf("SC_PAGE_SIZE") / 2**20


def process_tree(root: int) -> list[int]:
    """The pid ``root`` and all its descendants alive now."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(entry.name))
    tree, frontier = [], [root]
    while frontier:
        pid = frontier.pop()
        tree.append(pid)
        frontier.extend(children.get(pid, []))
    return tree


def resident_mib(pid: int) -> float:
    """Resident memory of one process in MiB, 0 if it has ended."""
    try:
        return int(Path(f"/proc/{pid}/statm").read_text().split()[1]) * PAGE_MIB
    except (OSError, IndexError):
        return 0.0


def episodes_done(out: Path) -> int:
    """Episodes in the progress files: every line after each file's first (the run's key)."""
    return sum(max(len(path.read_text().splitlines()) - 1, 0) for path in out.glob("episodes*.progress.jsonl"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    parser.add_argument("closed_loop_args", nargs=argparse.REMAINDER)
    args = parser.parse_args()
    passed = [a for a in args.closed_loop_args if a != "--"]
    command = [sys.executable, "-m", "eval.cli", "closed-loop", *passed, "--out", str(args.out)]
    args.out.mkdir(parents=True, exist_ok=True)
    print(" ".join(command[2:]), f"({platform.machine()}, {os.cpu_count()} cores)", flush=True)
    started = time.monotonic()
    child = subprocess.Popen(command)
    samples = []
    while True:
        finished = child.poll() is not None
        pids = process_tree(child.pid) if not finished else []
        rss = [resident_mib(pid) for pid in pids]
        # The progress file goes once the episodes are merged: the count done only grows.
        done = max(episodes_done(args.out), samples[-1]["episodes"] if samples else 0)
        sample = {"seconds": round(time.monotonic() - started, 1), "episodes": done,
                  "rss_total_mib": round(sum(rss), 1), "rss_max_mib": round(max(rss, default=0.0), 1),
                  "processes": len(pids)}
        if not finished:
            samples.append(sample)
        if finished:
            break
        time.sleep(args.every)
    with open(args.out / "soak.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=list(samples[0]) if samples else ["seconds"])
        writer.writeheader()
        writer.writerows(samples)
    total = max((s["episodes"] for s in samples), default=0)
    warm = [s for s in samples if s["episodes"] >= WARM_UP_FRACTION * total and s["processes"] > 1]
    if warm:
        first, last = warm[0], warm[-1]
        peak = max(s["rss_total_mib"] for s in warm)
        print(f"{total} episodes in {sample['seconds']:.0f} s; RSS after warm-up (episode {first['episodes']}) "
              f"{first['rss_total_mib']:.0f} MiB, at episode {last['episodes']} {last['rss_total_mib']:.0f} MiB, "
              f"peak {peak:.0f} MiB; samples in {args.out / 'soak.csv'}")
    sys.exit(child.returncode)


if __name__ == "__main__":
    main()
