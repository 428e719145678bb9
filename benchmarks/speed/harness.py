"""The shared harness of the speed benchmarks: interleaved timed blocks, the machine they ran on, a CSV of results.

A benchmark hands ``run_blocks`` its cases (a name -> a callable returning the seconds it measured, or None to have
the call itself timed); every block runs every case once, the order alternating from block to block (A B, B A, ...)
so that a change of load hits all cases alike. Each timing becomes one row of the benchmark's CSV, with the load
average when it was taken and the machine's columns (CPU model, the flags that decide the fast paths, torch's and
numpy's BLAS), appended to ``benchmarks/results/speed/<benchmark>.csv`` unless ``--no-csv``::

    from harness import Recorder, add_arguments, run_blocks
    rec = Recorder.from_args("ensemble_speed", args, params={"members": 7})
    rec.extend(run_blocks({"looped": loop, "vectorized": fit}, blocks=3))
    print(rec.table(baseline="looped"))
    rec.write()

``summarize`` gives each case's best and median over the blocks and, against a baseline, the median over blocks of
the ratio baseline / case within the same block.
"""

from __future__ import annotations

import csv
import datetime
import json
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from statistics import median

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "results" / "speed"

# The CPU flags that decide which kernels run: AVX2 (fp32 GEMM), AVX-512 and its BF16 instructions, AMX tiles.
FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
MACHINE_COLUMNS = ("cpu_model", "cpu_count", "cpu_flags", "torch_version", "torch_threads", "torch_blas",
                   "torch_cpu_capability", "numpy_version", "numpy_blas", "gpu", "python")  # fmt: skip
COLUMNS = ("benchmark", "case", "block", "position", "seconds", "load_1m", "tag", "params", "commit", "utc",
           *MACHINE_COLUMNS)  # fmt: skip


class HarnessError(ValueError):
    """A CSV that is not one of the harness's, or cases it cannot run; the message names the file or the value."""


def _cpuinfo(text: str | None = None) -> tuple[str, set[str]]:
    """(model name, flags) from /proc/cpuinfo's text (``platform.processor()`` and no flags where there is none)."""
    if text is None:
        try:
            text = Path("/proc/cpuinfo").read_text()
        except OSError:
            return platform.processor() or platform.machine(), set()
    model = re.search(r"^model name\s*:\s*(.+)$", text, re.M)
    flags = re.search(r"^flags\s*:\s*(.+)$", text, re.M)
    return (model.group(1).strip() if model else platform.processor() or platform.machine(),
            set(flags.group(1).split()) if flags else set())  # fmt: skip


def torch_build(config: str) -> tuple[str, str]:
    """(BLAS, CPU capability) from ``torch.__config__.show()``: ``BLAS_INFO=mkl`` and ``CPU capability usage: AVX2``
    (``unknown`` for a field the text lacks)."""
    blas = re.search(r"BLAS_INFO=([^,\s]+)", config)
    capability = re.search(r"CPU capability usage:\s*(\S+)", config)
    return (blas.group(1) if blas else "unknown"), (capability.group(1) if capability else "unknown")


def numpy_blas() -> str:
    """numpy's BLAS as its build records it: name and version (``numpy.show_config(mode="dicts")``)."""
    import numpy as np

    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
    except (TypeError, KeyError):  # numpy < 1.26 has no dicts mode
        return "unknown"
    return f"{blas.get('name', 'unknown')} {blas.get('version', '')}".strip()


def machine_info() -> dict[str, str]:
    """The columns that name the machine of a measurement (``MACHINE_COLUMNS``), as strings."""
    import numpy as np
    import torch

    model, flags = _cpuinfo()
    blas, capability = torch_build(torch.__config__.show())
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    return {
        "cpu_model": model, "cpu_count": str(os.cpu_count()),
        "cpu_flags": " ".join(f for f in FLAGS if f in flags) or "none",
        "torch_version": torch.__version__, "torch_threads": str(torch.get_num_threads()), "torch_blas": blas,
        "torch_cpu_capability": capability, "numpy_version": np.__version__, "numpy_blas": numpy_blas(),
        "gpu": gpu, "python": platform.python_version(),
    }  # fmt: skip


def load_average() -> float:
    """The 1-minute load average (NaN where the OS has none)."""
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def block_order(names: list[str], block: int) -> list[str]:
    """The cases' order in ``block``: as given in even blocks, reversed in odd ones (A B, B A, A B, ...)."""
    return list(names) if block % 2 == 0 else list(reversed(names))


@dataclass
class Measurement:
    case: str
    block: int
    position: int
    seconds: float
    load_1m: float


def run_blocks(cases: dict[str, Callable[[], float | None]], blocks: int, warmup: bool = False,
               clock: Callable[[], float] = time.perf_counter) -> list[Measurement]:  # fmt: skip
    """Run every case once per block, the order alternating between blocks (``block_order``); each call returns the
    seconds it measured itself (e.g. per gradient step) or None, and then the call's wall time is taken. With
    ``warmup``, every case runs once first, untimed."""
    if blocks < 1:
        raise HarnessError(f"blocks must be at least 1, got {blocks}")
    if not cases:
        raise HarnessError("no cases to time")
    if warmup:
        for fn in cases.values():
            fn()
    out = []
    for block in range(blocks):
        for position, name in enumerate(block_order(list(cases), block)):
            load = load_average()
            t0 = clock()
            measured = cases[name]()
            seconds = clock() - t0 if measured is None else float(measured)
            out.append(Measurement(name, block, position, seconds, load))
    return out


def summarize(measurements: Iterable[Measurement], baseline: str | None = None) -> dict[str, dict[str, float]]:
    """Per case: ``best`` and ``median`` seconds over its blocks, ``blocks``, and with a ``baseline`` ``ratio``, the
    median over the blocks both ran of baseline seconds / case seconds (above 1: the case is faster)."""
    by_case: dict[str, dict[int, float]] = {}
    for m in measurements:
        by_case.setdefault(m.case, {})[m.block] = min(m.seconds, by_case.get(m.case, {}).get(m.block, float("inf")))
    if baseline is not None and baseline not in by_case:
        raise HarnessError(f"baseline {baseline!r} is not a case (cases: {', '.join(by_case)})")
    out = {}
    for case, blocks in by_case.items():
        row = {"best": min(blocks.values()), "median": median(blocks.values()), "blocks": float(len(blocks))}
        if baseline is not None:
            base = by_case[baseline]
            row["ratio"] = median(base[b] / s for b, s in blocks.items() if b in base)
        out[case] = row
    return out


def git_commit(root: Path = ROOT) -> str:
    """The short commit of the code measured, ``+`` when the work tree has changes; ``unknown`` outside git."""
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+" if dirty else "")


def read_csv(path: str | os.PathLike) -> list[dict[str, str]]:
    """The rows of a harness CSV; a file whose header is not ``COLUMNS`` raises ``HarnessError`` naming it."""
    path = Path(path)
    if not path.is_file():
        raise HarnessError(f"{path}: no such file")
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if tuple(reader.fieldnames or ()) != COLUMNS:
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or ())]
            raise HarnessError(f"{path}: not a speed-harness CSV (columns missing: {', '.join(missing) or 'none'}, "
                               "or in another order)")  # fmt: skip
        return list(reader)


def write_csv(path: str | os.PathLike, rows: list[dict[str, object]]) -> Path:
    """Append ``rows`` (dicts with every column of ``COLUMNS``) to the CSV at ``path``, checked before anything is
    written, through a temporary file renamed onto it."""
    path = Path(path)
    for row in rows:
        missing = [c for c in COLUMNS if c not in row]
        if missing:
            raise HarnessError(f"{path}: a row lacks the columns {', '.join(missing)}")
    existing = read_csv(path) if path.exists() else []
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore", lineterminator="\n")
            writer.writeheader()
            writer.writerows(existing)
            writer.writerows(rows)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def add_arguments(parser) -> None:
    """The options every speed benchmark takes: where its CSV goes, none, and a tag for its rows."""
    parser.add_argument("--csv", type=Path, default=None,
                        help="append the measurements here (default: benchmarks/results/speed/<benchmark>.csv)")
    parser.add_argument("--no-csv", action="store_true", help="print only, write no CSV")
    parser.add_argument("--tag", default="", help="a free label stored in every row (e.g. the side of an A/B run)")


class Recorder:
    """The rows of one benchmark run: its measurements with the run's parameters, commit and machine columns."""

    def __init__(self, benchmark: str, params: dict | None = None, csv_path: Path | None = None, tag: str = "",
                 machine: dict[str, str] | None = None) -> None:  # fmt: skip
        self.benchmark = benchmark
        self.params = dict(params or {})
        self.csv_path = csv_path
        self.tag = tag
        self.machine = machine if machine is not None else machine_info()
        self.commit = git_commit()
        self.measurements: list[Measurement] = []

    @classmethod
    def from_args(cls, benchmark: str, args, params: dict | None = None) -> Recorder:
        path = None if args.no_csv else (args.csv or RESULTS / f"{benchmark}.csv")
        return cls(benchmark, params, path, args.tag)

    def extend(self, measurements: Iterable[Measurement]) -> list[Measurement]:
        measurements = list(measurements)
        self.measurements += measurements
        return measurements

    def add(self, case: str, seconds: float, block: int = 0, position: int = 0) -> None:
        """One measurement taken outside ``run_blocks`` (a run too long to repeat)."""
        self.measurements.append(Measurement(case, block, position, float(seconds), load_average()))

    def rows(self) -> list[dict[str, object]]:
        utc = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        params = json.dumps(self.params, sort_keys=True)
        return [{"benchmark": self.benchmark, "case": m.case, "block": m.block, "position": m.position,
                 "seconds": repr(m.seconds), "load_1m": f"{m.load_1m:.2f}", "tag": self.tag, "params": params,
                 "commit": self.commit, "utc": utc, **self.machine} for m in self.measurements]  # fmt: skip

    def header(self) -> str:
        m = self.machine
        return (f"{m['cpu_model']} ({m['cpu_count']} CPUs, flags: {m['cpu_flags']}), torch {m['torch_version']} "
                f"BLAS {m['torch_blas']} ({m['torch_cpu_capability']}), numpy BLAS {m['numpy_blas']}, "
                f"load average {load_average():.2f}")  # fmt: skip

    def table(self, baseline: str | None = None, scale: float = 1.0, unit: str = "s") -> str:
        """A markdown table: best and median per case over the blocks and, with a baseline, the ratio."""
        summary = summarize(self.measurements, baseline)
        head = f"| case | best {unit} | median {unit} | blocks |" + (f" {baseline} / case |" if baseline else "")
        lines = [head, "|---" * (4 + bool(baseline)) + "|"]
        for case, s in summary.items():
            line = f"| {case} | {s['best'] * scale:.3f} | {s['median'] * scale:.3f} | {int(s['blocks'])} |"
            lines.append(line + (f" {s['ratio']:.2f}x |" if baseline else ""))
        return "\n".join(lines)

    def write(self) -> Path | None:
        if self.csv_path is None or not self.measurements:
            return None
        path = write_csv(self.csv_path, self.rows())
        print(f"-> {path} ({len(self.measurements)} rows)")
        return path


def main(argv: list[str] | None = None) -> int:
    """``harness.py``: print the machine's columns; ``harness.py record BENCHMARK CASE SECONDS [CASE SECONDS ...]``:
    append one run of one or more rows (the shell benchmarks' way into the CSVs)."""
    import argparse

    parser = argparse.ArgumentParser(prog="harness.py", description=main.__doc__)
    sub = parser.add_subparsers(dest="command")
    record = sub.add_parser("record", help="append one run to benchmarks/results/speed/<benchmark>.csv")
    record.add_argument("benchmark")
    record.add_argument("measurements", nargs="+", metavar="CASE SECONDS", help="pairs of a case and its seconds")
    record.add_argument("--params", default="{}", help="the run's settings, a JSON object")
    add_arguments(record)
    args = parser.parse_args(argv)
    if args.command is None:
        print(json.dumps(machine_info(), indent=2))
        return 0
    try:
        params = json.loads(args.params)
        if not isinstance(params, dict):
            raise ValueError("not an object")
    except ValueError as exc:
        print(f"harness.py: error: --params: not a JSON object ({exc}): {args.params!r}", file=sys.stderr)
        return 2
    items = args.measurements
    if len(items) % 2:
        print(f"harness.py: error: record takes CASE SECONDS pairs, got {len(items)} values", file=sys.stderr)
        return 2
    rec = Recorder.from_args(args.benchmark, args, params)
    for case, text in zip(items[::2], items[1::2], strict=True):
        try:
            seconds = float(text)
        except ValueError:
            seconds = float("nan")
        if not seconds >= 0 or seconds == float("inf"):
            print(f"harness.py: error: seconds must be a finite number >= 0, got {text}", file=sys.stderr)
            return 2
        rec.add(case, seconds)
    try:
        rec.write()
    except HarnessError as exc:
        print(f"harness.py: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
