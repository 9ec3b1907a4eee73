"""Scale-out of a frame-design sweep on Dask: trials per second on 1 and 2 workers,
measured in this run, and the projection to 10^5-10^6 localizations.

Usage::

    python benchmarks/bench_scaleout.py [--trials 2] [--workers 1,2] [--seed 0]
                                        [--out docs/benchmark-scaleout] [--force]
    python benchmarks/bench_scaleout.py --full-trials 500 --scheduler tcp://HOST:PORT --out sweep/

The sweep (:func:`frame_design_study`) crosses the four shipped frame models with five
tube radii: 20 conditions, each trial rendering one phantom and localizing it with
every variant of the method grid (12: three solvers x plain / robust x flip /
centroid), so ``T`` trials per condition are ``240 T`` localizations; 500 trials per
condition are 1.2 x 10^5 localizations and 5,000 are 1.2 x 10^6.

Measurement (the default): the same sample of the sweep (``--trials`` per condition,
seed ``--seed``) runs in this process (serial) and on a Dask ``LocalCluster`` of each
``--workers`` count (single-threaded worker processes on the loopback interface).
Each run's wall time counts the trials only (from the first task sent to the last row
back), after the workers started and imported zframe; its CPU time is the workers'
``time.process_time`` over the same span. It checks that every run gave the same
numbers (all ``results.csv`` columns but ``seconds``), then writes ``OUT/report.md``,
``OUT/scaleout.png`` and ``OUT/measurements.json``: trials and localizations per
wall-clock and per CPU second per run, the 1 -> 2 worker speed-up, and the projected
wall time of 10^5 and 10^6 localizations on 1-512 idle single-core workers (from the
measured CPU time per localization; trials are independent, sent 8 per Dask future,
so linear scaling is assumed and said so). Every figure is from this run; on a shared
machine the wall-clock rates depend on the load, which is printed.

Full sweep: ``--full-trials N`` runs the whole sweep on ``--scheduler`` (``local`` or a
scheduler address) and writes ``OUT/results.csv`` and ``OUT/run.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
from pathlib import Path

import numpy as np

from zframe.bench import BenchConfig, Condition, Study, grid, run_trials, write_csv
from zframe.bench.runner import check_out_dir, software_versions
from zframe.figures import png_bytes

#: Frame models and the pixel size that fits each in a 256 x 256 field of view (mm).
FRAMES = (("z001", 0.5), ("z004", 0.6), ("z002", 1.0), ("z003", 1.0))
#: Tube radii of the sweep, mm.
RADII_MM = (1.5, 2.0, 2.5, 3.0, 4.0)
#: Localizations to project.
TARGETS = (1e5, 1e6)


def frame_design_study() -> Study:
    """Frame model x tube radius, every variant of the method grid, on the ``paper`` acquisition."""
    conds = tuple(
        Condition(f"{frame} r={r:g}", grid(), "paper",
                  {"frame": frame, "tube_radius_mm": float(r), "pixel_spacing_mm": [px, px]},
                  "tube_radius_mm", float(r))
        for frame, px in FRAMES for r in RADII_MM
    )
    return Study("frame-design", "Frame design (scale-out sample)",
                 "Each shipped frame model with tube radii " + ", ".join(f"{r:g}" for r in RADII_MM)
                 + " mm, paper acquisition, every method-grid variant.", conds)


def _numbers(rows):
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


def _same(a, b) -> bool:
    if len(a) != len(b):
        return False
    for x, y in zip(_numbers(a), _numbers(b)):
        for k in x:
            u, v = x[k], y[k]
            if isinstance(u, float) and math.isnan(u):
                if not (isinstance(v, float) and math.isnan(v)):
                    return False
            elif u != v:
                return False
    return True


def _load() -> str:
    try:
        one, five, _ = os.getloadavg()
        return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} cores"
    except OSError:
        return f"{os.cpu_count()} cores"


def _hours(s: float) -> str:
    return f"{s / 3600:.3g} h" if s >= 3600 else f"{s / 60:.3g} min"


def _figure(runs, loc_per_cpu_s: float):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 4.6), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    names = [r["name"] for r in runs]
    x = np.arange(len(runs))
    wall = [r["localizations_per_s"] for r in runs]
    cpu = [r["localizations_per_cpu_s"] * r["workers"] for r in runs]
    a1.bar(x - 0.2, wall, 0.4, label="measured: localizations per wall-clock second")
    a1.bar(x + 0.2, cpu, 0.4, label="localizations per second on as many idle cores\n(from the CPU time per localization)")
    for i, (w, c) in enumerate(zip(wall, cpu)):
        a1.annotate(f"{w:.1f}", (i - 0.2, w), ha="center", va="bottom", fontsize=8)
        a1.annotate(f"{c:.1f}", (i + 0.2, c), ha="center", va="bottom", fontsize=8)
    a1.set_xticks(x, [n.replace(", ", "\n") for n in names], fontsize=8)
    a1.set_ylabel("localizations per second")
    a1.set_ylim(0, max(wall + cpu) * 1.35)
    a1.legend(fontsize=7, loc="upper left")
    a1.set_title("measured in this run", fontsize=10)
    a1.grid(axis="y", alpha=0.3)
    w = np.array([1, 2, 4, 8, 16, 32, 64, 128, 256, 512], float)
    for k, n in enumerate(TARGETS):
        a2.loglog(w, n / (loc_per_cpu_s * w) / 3600.0, marker="o", ms=3, color=f"C{k}",
                  label=f"{n:.0e} localizations, idle cores (projection)")
        pts = [(r["workers"], n / r["localizations_per_s"] / 3600.0) for r in runs if r["name"].startswith("Dask")]
        a2.plot([p[0] for p in pts], [p[1] for p in pts], ls="none", marker="s", ms=8, mfc="none", color=f"C{k}",
                label=f"{n:.0e}, at this run's measured wall-clock rate")
    a2.set_xlabel("Dask workers (one core each)")
    a2.set_ylabel("wall time (hours)")
    a2.set_title("projection: independent trials, one core per worker", fontsize=10)
    a2.axhline(1.0, color="0.5", lw=0.8, ls="--")
    a2.grid(alpha=0.3, which="both")
    a2.legend(fontsize=7)
    fig.suptitle("Frame-design sweep on Dask distributed")
    return png_bytes(fig, dpi=110, tight=True)


def measure(args) -> int:
    study = frame_design_study()
    out = check_out_dir(args.out, args.force)
    workers = [int(w) for w in args.workers.split(",")]
    n_loc_per_trial = len(study.conditions[0].variants)
    base = dict(studies=(study.name,), trials=args.trials, seed=args.seed, study_spec=study.name)
    runs, reference = [], None
    load_before = _load()
    for name, cfg in [("in-process, serial", BenchConfig(workers=1, **base))] + [
            (f"Dask LocalCluster, {w} worker{'s' if w > 1 else ''}", BenchConfig(workers=w, scheduler="local", **base))
            for w in workers]:
        info: list = []
        rows = run_trials(cfg, studies=[study], info=info)
        run = info[0]
        if reference is None:
            reference = rows
        same = _same(reference, rows)
        n_trials, n_loc = run.n_tasks, len(rows)  # one row per localization (absolute measure)
        runs.append({
            "name": name, "workers": cfg.workers if cfg.scheduler else 1, "executor": run.executor,
            "trials": n_trials, "localizations": n_loc, "elapsed_s": run.elapsed_s, "startup_s": run.startup_s,
            "cpu_s": run.cpu_s, "trials_per_s": n_trials / run.elapsed_s, "localizations_per_s": n_loc / run.elapsed_s,
            "localizations_per_cpu_s": n_loc / run.cpu_s, "same_numbers_as_serial": same,
            "ok": sum(r["ok"] for r in rows),
        })
        print(f"{name:32s} {n_trials} trials, {n_loc} localizations in {run.elapsed_s:7.1f} s "
              f"(+{run.startup_s:.1f} s start; {run.cpu_s:.1f} CPU s): {runs[-1]['trials_per_s']:.3f} trials/s, "
              f"{runs[-1]['localizations_per_s']:.2f} localizations/s; same numbers as serial: {same}", flush=True)
        if not same:
            print("ERROR: the numbers differ from the serial run", file=sys.stderr)
            return 1
    load_after = _load()
    dask = [r for r in runs if r["name"].startswith("Dask")]
    one = next(r for r in dask if r["workers"] == 1)
    two = next((r for r in dask if r["workers"] == 2), None)
    speedup = two["localizations_per_s"] / one["localizations_per_s"] if two else float("nan")
    # CPU time per localization on the Dask workers (all runs pooled): what one idle core does.
    loc_per_cpu_s = sum(r["localizations"] for r in dask) / sum(r["cpu_s"] for r in dask)
    versions = software_versions()
    proj = {f"{n:.0e}": {str(w): n / (loc_per_cpu_s * w) for w in (1, 2, 16, 64, 256)} for n in TARGETS}
    meta = {"command": " ".join(["python", "benchmarks/bench_scaleout.py"] + sys.argv[1:]), "runs": runs,
            "speedup_2_workers": speedup, "localizations_per_cpu_s": loc_per_cpu_s, "projection_s": proj,
            "load_before": load_before, "load_after": load_after, "versions": versions,
            "conditions": len(study.conditions), "variants": n_loc_per_trial, "trials": args.trials,
            "seed": args.seed}
    (out / "measurements.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    write_outputs(meta, out)
    print(f"speed-up 1 -> 2 workers {speedup:.2f}x; {loc_per_cpu_s:.2f} localizations per CPU s; "
          f"wrote {out / 'report.md'}, {out / 'scaleout.png'}")
    return 0


def write_outputs(meta: dict, out: Path) -> None:
    """``report.md`` and ``scaleout.png`` from a run's measurements (``measurements.json``)."""
    runs, loc_per_cpu_s, speedup, proj = (meta["runs"], meta["localizations_per_cpu_s"],
                                          meta["speedup_2_workers"], meta["projection_s"])
    versions, n_loc_per_trial, n_conditions = meta["versions"], meta["variants"], meta["conditions"]
    (out / "scaleout.png").write_bytes(_figure(runs, loc_per_cpu_s))
    lines = [
        "# Frame-design sweep on Dask: measured throughput and projection", "",
        f"Every figure here was measured by `{meta['command']}` in one run "
        f"(Python {platform.python_version()}, zframe git {versions.get('zframe git', 'unknown')}, "
        f"distributed {versions.get('distributed')}); machine: {meta['load_before']} before, {meta['load_after']} after. "
        "Other jobs shared these cores, so the wall-clock rates are what this run got, not what the code "
        "does on idle cores; the CPU time per localization is the load-independent figure.", "",
        f"The sweep crosses the {len(FRAMES)} shipped frame models ({', '.join(f for f, _ in FRAMES)}) with "
        f"{len(RADII_MM)} tube radii ({', '.join(f'{r:g}' for r in RADII_MM)} mm): {n_conditions} "
        f"conditions; one trial renders a `paper`-acquisition phantom and localizes it with each of the "
        f"{n_loc_per_trial} method-grid variants. This run sampled {meta['trials']} trial(s) per condition "
        f"(seed {meta['seed']}): {runs[0]['trials']} trials, {runs[0]['localizations']} localizations per run, "
        "the same trials in every run.", "",
        "| run | trials' wall time (s) | start-up (s) | CPU (s) | trials / s | localizations / s | "
        "localizations / CPU s | same numbers as serial |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(f"| {r['name']} | {r['elapsed_s']:.1f} | {r['startup_s']:.1f} | {r['cpu_s']:.1f} | "
                     f"{r['trials_per_s']:.3f} | {r['localizations_per_s']:.2f} | {r['localizations_per_cpu_s']:.2f} | "
                     f"{'yes' if r['same_numbers_as_serial'] else 'NO'} |")
    lines += [
        "",
        f"Measured wall-clock speed-up from 1 to 2 Dask workers on this shared machine: {speedup:.2f}x (on a "
        "loaded machine each extra worker process also gets its own share of the cores, so this is not a "
        "measure of Dask's efficiency; the CPU time is). "
        f"CPU time per localization on the Dask workers: {1e3 / loc_per_cpu_s:.0f} ms "
        f"({loc_per_cpu_s:.1f} localizations per CPU second, render included).", "",
        "Projected wall time of the full sweep on idle cores, one single-threaded worker per core: "
        "localizations / (localizations per CPU second x workers). Trials are independent and sent 8 per Dask "
        "future (each future is seconds of work against about 1 ms of scheduler overhead), so the projection "
        "assumes linear scaling; it is an extrapolation from the measured CPU rate, not a measurement beyond "
        "2 workers.", "",
        "| localizations | trials per condition | 1 worker | 2 workers | 16 workers | 64 workers | 256 workers |",
        "|---|---|---|---|---|---|---|",
    ]
    for n in TARGETS:
        p = proj[f"{n:.0e}"]
        lines.append(f"| {n:.0e} | {n / (n_conditions * n_loc_per_trial):.0f} | "
                     + " | ".join(_hours(p[str(w)]) for w in (1, 2, 16, 64, 256)) + " |")
    lines += [
        "", "![Measured throughput and projection](scaleout.png)", "",
        "To run the sweep itself on a cluster (the numbers equal a local run's for the same seed):", "",
        "```", "dask scheduler                             # on one machine",
        "dask worker tcp://HOST:8786 --nthreads 1   # on each worker machine, with zframe[distributed] installed",
        "python benchmarks/bench_scaleout.py --full-trials 500 --scheduler tcp://HOST:8786 --out sweep/", "```", "",
    ]
    (out / "report.md").write_text("\n".join(lines), encoding="utf-8")


def full(args) -> int:
    study = frame_design_study()
    out = check_out_dir(args.out, args.force)
    cfg = BenchConfig(studies=(study.name,), trials=args.full_trials, seed=args.seed, workers=args.workers_full,
                      scheduler=args.scheduler, study_spec=study.name)
    info: list = []
    rows = run_trials(cfg, progress=sys.stderr.isatty(), studies=[study], info=info)
    write_csv(rows, out / "results.csv")
    run = info[0]
    (out / "run.json").write_text(json.dumps({"config": cfg.__dict__, "executor": run.executor,
                                              "elapsed_s": run.elapsed_s, "localizations": len(rows),
                                              "versions": software_versions()}, indent=2, default=list) + "\n")
    print(f"{len(rows)} localizations in {run.elapsed_s:.0f} s on {run.executor}: "
          f"{len(rows) / run.elapsed_s:.1f} per second; wrote {out / 'results.csv'}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--render", metavar="DIR", help="rewrite DIR/report.md and DIR/scaleout.png from DIR/measurements.json")
    ap.add_argument("--trials", type=int, default=2, help="trials per condition of the measured sample (default 2)")
    ap.add_argument("--workers", default="1,2", help="Dask LocalCluster sizes to measure (default 1,2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="docs/benchmark-scaleout")
    ap.add_argument("--force", action="store_true", help="overwrite the files in a non-empty --out")
    ap.add_argument("--full-trials", type=int, help="run the whole sweep with this many trials per condition")
    ap.add_argument("--scheduler", default="local", help="for --full-trials: 'local' or tcp://HOST:PORT")
    ap.add_argument("--workers-full", type=int, default=os.cpu_count() or 1,
                    help="for --full-trials --scheduler local: LocalCluster size (default: all cores)")
    args = ap.parse_args(argv)
    import logging

    logging.getLogger("distributed").setLevel(logging.ERROR)
    if args.render:
        out = Path(args.render)
        write_outputs(json.loads((out / "measurements.json").read_text(encoding="utf-8")), out)
        return 0
    return full(args) if args.full_trials else measure(args)


if __name__ == "__main__":
    sys.exit(main())
