"""``python -m benchmarks [--quick] [--only NAME ...] [--out PATH]``: run the suite (issue 6).

Prints one summary table (every headline figure with its target) and the detail table of each
benchmark, and writes ``benchmarks/RESULTS.md`` (machine, versions, date, the tables, the notes)
plus ``RESULTS.json`` beside it with every number. ``--quick`` runs each benchmark at a small size
(seconds, for checking that it works; its figures are not the benchmark's). A benchmark whose
optional dependency is missing (torch for the PyTorch baseline) is reported as skipped.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import importlib
import json
import math
import os
import platform
import sys
import time
import traceback
from importlib import metadata
from pathlib import Path

from benchmarks import Result

# Benchmark modules in issue order (item number → module under benchmarks/).
BENCHMARKS = {
    "gradient": "benchmarks.bench_gradient",
    "forward": "benchmarks.bench_forward",
    "online": "benchmarks.bench_online",
    "scaling": "benchmarks.bench_scaling",
    "solvers": "benchmarks.bench_solvers",
    "flops": "benchmarks.bench_flops",
    "sharding": "benchmarks.bench_sharding",
}

PACKAGES = (
    "distil_jax",
    "jax",
    "jaxlib",
    "diffrax",
    "equinox",
    "optax",
    "numpy",
    "scipy",
    "casadi",
    "torch",
    "torchdiffeq",
)


def machine_info() -> dict[str, object]:
    """CPU model, core count, OS, Python and package versions, JAX devices, date."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    import jax

    return {
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "load_average": [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else [],
        "os": platform.platform(),
        "python": platform.python_version(),
        "jax_devices": [str(d) for d in jax.devices()],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "versions": versions,
    }


def _fmt(value) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.3g}"
    return str(value)


def _table(columns: list[str], rows: list[list[object]]) -> str:
    """A Markdown table (also readable as plain text)."""
    cells = [[_fmt(c) for c in row] for row in rows]
    widths = [max(len(str(h)), *(len(r[i]) for r in cells)) for i, h in enumerate(columns)]
    line = lambda r: (
        "| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) + " |"
    )
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(columns), sep, *(line(r) for r in cells)])


def _summary_rows(results: dict[str, Result | str]) -> list[list[object]]:
    rows = []
    for name, res in results.items():
        if isinstance(res, str):
            rows.append([name, res, "", "", ""])
            continue
        for fig in res.figures:
            met = fig.met
            status = "" if met is None else ("met" if met else "MISSED")
            rows.append(
                [name, fig.name, f"{_fmt(fig.value)} {fig.unit}".strip(), fig.target, status]
            )
    return rows


def render_markdown(info, results, *, quick: bool, wall: float) -> str:
    v = info["versions"]
    lines = [
        "# distil_jax benchmark results",
        "",
        "Written by `python -m benchmarks" + (" --quick" if quick else "") + "` (issue 6). "
        "Every ratio is measured side by side in the same run; times are medians over repeats; "
        "compile time (first call minus a typical call) is reported apart from run time. "
        "Nothing here is asserted in CI.",
        "",
    ]
    if quick:
        lines += ["**Quick run: tiny sizes, the figures are not the benchmark's.**", ""]
    lines += [
        "## Machine",
        "",
        f"- Date: {info['date']}; suite wall time {wall:.0f} s",
        f"- CPU: {info['cpu']}, {info['cores']} cores; load average (1, 5, 15 min) at start "
        f"{info['load_average']}"
        + (f", at end {info['load_average_end']}" if info.get("load_average_end") else ""),
        f"- OS: {info['os']}; Python {info['python']}",
        f"- JAX devices: {', '.join(info['jax_devices'])}",
        "- Versions: " + ", ".join(f"{k} {val}" for k, val in v.items()),
    ]
    # The suite itself keeps about `cores` threads busy; more load means other work competed.
    loads = info["load_average"] + info.get("load_average_end", [])
    if loads and info["cores"] and max(loads) > info["cores"] + 1:
        lines.append(
            f"- **Shared machine**: the load average exceeded {info['cores'] + 1} on "
            f"{info['cores']} cores, so other work competed for the CPU during the run; absolute "
            "times are inflated and noisy (the side-by-side ratios less so)."
        )
    lines += [
        "",
        "## Summary",
        "",
        _table(["benchmark", "figure", "value", "target", "status"], _summary_rows(results)),
        "",
    ]
    for name, res in results.items():
        if isinstance(res, str):
            lines += [f"## {name}", "", res, ""]
            continue
        lines += [f"## {name}: {res.title}", "", _table(res.columns, res.rows), ""]
        lines += [f"- {note}" for note in res.notes]
        lines.append("")
    return "\n".join(lines)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float | int | str | bool) or obj is None:
        return obj
    try:
        import numpy as np

        arr = np.asarray(obj)
        return arr.tolist()
    except Exception:
        return str(obj)


def run_suite(names: list[str], *, quick: bool) -> dict[str, Result | str]:
    results: dict[str, Result | str] = {}
    for name in names:
        print(f"[benchmarks] {name} ...", flush=True)
        start = time.perf_counter()
        try:
            module = importlib.import_module(BENCHMARKS[name])
            results[name] = module.run(quick=quick)
        except ModuleNotFoundError as err:
            if err.name in ("torch", "torchdiffeq"):
                results[name] = (
                    f"skipped: {err.name} is not installed (pip install 'distil_jax[bench]')"
                )
            else:
                raise
        except Exception as err:  # report and carry on with the others
            traceback.print_exc()
            results[name] = f"FAILED: {type(err).__name__}: {err}"
        print(f"[benchmarks] {name} done in {time.perf_counter() - start:.1f} s", flush=True)
    return results


def _results_from_json(payload: dict) -> dict[str, Result | str]:
    from benchmarks import Figure

    out: dict[str, Result | str] = {}
    for name, r in payload["results"].items():
        if isinstance(r, str):
            out[name] = r
            continue
        figures = [Figure(f["name"], f["value"], f["target"], f["unit"]) for f in r["figures"]]
        out[name] = Result(
            name, r["title"], figures, r["columns"], r["rows"], r["notes"], r.get("data", {})
        )
    return out


def rerender(json_path: Path, out: Path | None) -> int:
    """Write the Markdown report of a saved RESULTS.json (beside it unless ``out``)."""
    payload = json.loads(Path(json_path).read_text())
    results = _results_from_json(payload)
    md = render_markdown(
        payload["machine"], results, quick=payload["quick"], wall=payload["wall_s"]
    )
    out = Path(json_path).with_suffix(".md") if out is None else out
    out.write_text(md)
    print(f"wrote {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--quick", action="store_true", help="tiny sizes (checks, not figures)")
    parser.add_argument(
        "--only",
        nargs="+",
        choices=sorted(BENCHMARKS),
        metavar="NAME",
        help=f"run only these benchmarks ({', '.join(BENCHMARKS)})",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="Markdown report path, JSON written beside it (default benchmarks/RESULTS.md, "
        "or benchmarks/RESULTS.quick.md with --quick so that a check never overwrites results)",
    )
    parser.add_argument(
        "--from-json",
        type=Path,
        default=None,
        metavar="JSON",
        help="do not run: re-render the Markdown report from a RESULTS.json written earlier",
    )
    args = parser.parse_args(argv)
    if args.from_json is not None:
        return rerender(args.from_json, args.out)
    if args.out is None:
        args.out = Path(__file__).with_name("RESULTS.quick.md" if args.quick else "RESULTS.md")
    names = [n for n in BENCHMARKS if args.only is None or n in args.only]
    info = machine_info()
    start = time.perf_counter()
    results = run_suite(names, quick=args.quick)
    wall = time.perf_counter() - start
    if hasattr(os, "getloadavg"):
        info["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
    md = render_markdown(info, results, quick=args.quick, wall=wall)
    print()
    print(_table(["benchmark", "figure", "value", "target", "status"], _summary_rows(results)))
    for name, res in results.items():
        if not isinstance(res, str):
            print(f"\n{name}: {res.title}\n{_table(res.columns, res.rows)}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(md)
    payload = {
        "quick": args.quick,
        "machine": info,
        "wall_s": wall,
        "results": {
            name: res
            if isinstance(res, str)
            else {
                "title": res.title,
                "figures": [
                    {
                        "name": f.name,
                        "value": f.value,
                        "unit": f.unit,
                        "target": f.target,
                        "met": f.met,
                    }
                    for f in res.figures
                ],
                "columns": res.columns,
                "rows": res.rows,
                "notes": res.notes,
                "data": res.data,
            }
            for name, res in results.items()
        },
    }
    args.out.with_suffix(".json").write_text(json.dumps(_jsonable(payload), indent=1))
    print(f"\nwrote {args.out} and {args.out.with_suffix('.json')}")
    failed = [n for n, r in results.items() if isinstance(r, str) and r.startswith("FAILED")]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
