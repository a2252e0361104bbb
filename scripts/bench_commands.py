"""Wall times of the commands the README quotes, as a newcomer would type them, with the machine.

    python scripts/bench_commands.py [--repeats 5] [--slow]

Each command runs in a fresh process (medians of ``--repeats`` runs; machines are shared and
noisy), beside ``python -c pass`` as the floor of any Python start-up, so the ratio says what is
ours. ``--slow`` adds the README's ``bench rect`` commands (minutes), run once each.
"""
from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_data" / "phantom_default"
ELASTOMAP = [sys.executable, "-m", "elastomap.pipeline"]


def machine() -> str:
    model = "unknown CPU"
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        model = next((line.split(":", 1)[1].strip() for line in cpuinfo.read_text().splitlines()
                      if line.startswith("model name")), model)
    threads = {name: os.environ.get(name, "unset") for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}, {threads}"


def seconds(command: list[str], *, before=None) -> float:
    if before is not None:
        before()
    start = time.perf_counter()
    subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def median_of(command, repeats, *, before=None) -> float:
    return statistics.median(seconds(command, before=before) for _ in range(repeats))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--slow", action="store_true", help="also the README's bench rect commands (minutes)")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="elastomap-bench-"))
    out = work / "out"
    fresh = lambda: shutil.rmtree(out, ignore_errors=True)  # noqa: E731
    floor = median_of([sys.executable, "-c", "pass"], args.repeats)
    rows = [("python -c pass", floor, args.repeats),
            ("elastomap --help", median_of(ELASTOMAP + ["--help"], args.repeats), args.repeats),
            ("elastomap run sample_data/phantom_default (first run)",
             median_of(ELASTOMAP + ["run", str(SAMPLE), "--out", str(out), "-q"], args.repeats, before=fresh),
             args.repeats)]
    seconds(ELASTOMAP + ["run", str(SAMPLE), "--out", str(out), "-q"])
    rows.append(("elastomap run sample_data/phantom_default (identical rerun)",
                 median_of(ELASTOMAP + ["run", str(SAMPLE), "--out", str(out), "-q"], args.repeats), args.repeats))
    if args.slow:
        base = ["bench", "rect", "--method", "npfsi", "--noise", "gaussian", "--snr", "30", "--seed", "0", "-q"]
        rows.append(("elastomap bench rect --method npfsi ... --crb", seconds(ELASTOMAP + base + ["--crb"]), 1))
        rows.append(("elastomap bench rect --method npfsi ... --prior tv",
                     seconds(ELASTOMAP + base + ["--prior", "tv"]), 1))
    shutil.rmtree(work, ignore_errors=True)
    print(f"machine: {machine()}")
    print(f"{'command':<62}{'median s':>10}{'x python':>10}{'runs':>6}")
    for name, value, runs in rows:
        print(f"{name:<62}{value:10.2f}{value / floor:10.1f}{runs:6d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
