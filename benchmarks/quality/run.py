"""Command-line entry point: ``python -m benchmarks.quality [--config cpu|gpu|tiny]
[--seeds 3] [--out DIR] [--workers 2] [--no-sweeps] [--resume | --report-only]``.

Generates the synthetic data once, runs every (matcher, seed) job and the ESWN
hyper-parameter sweep (r, L, D_s) in a small process pool (one thread per worker), then
writes results.json, results.md and PNG plots under --out and prints the tables.

Each finished job is appended to --out/jobs.jsonl at once, so a run cut short (a device call's
time limit, say) keeps what it finished: ``--resume`` runs only the jobs missing there (same
config, seeds and sweep), ``--report-only`` writes the tables and plots from the jobs there
without training anything (the tables then say how many runs each figure has).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import queue
import sys
import time
from typing import Dict, List

import numpy as np

from benchmarks.quality.data import make_dataset
from benchmarks.quality.train import CONFIGS, TrainConfig, run_job

METHODS = ("dual_softmax", "sinkhorn", "eswn")
LABELS = {"dual_softmax": "dual-softmax", "sinkhorn": "Sinkhorn (dustbin)", "eswn": "ESWN"}
SPLITS = {"match": "high overlap (>=45%)", "lomatch": "low overlap (<45%)"}

# --------------------------------------------------------------------------- jobs
_W: Dict = {}


def _init_worker(data, cfg, q):
    os.environ.setdefault("ESWN_OPS_QUIET", "1")
    import torch
    torch.set_num_threads(cfg.threads)
    _W.update(data=data, cfg=cfg, q=q)


def _worker(job):
    q = _W["q"]
    pending = [0]

    def progress(k):
        pending[0] += k
        if pending[0] >= 5:
            q.put(pending[0])
            pending[0] = 0

    out = run_job(job, _W["data"], _W["cfg"], progress)
    if pending[0]:
        q.put(pending[0])
    return out


def make_jobs(cfg: TrainConfig, seeds: int, methods=METHODS, sweeps: bool = True) -> List[Dict]:
    jobs = [{"method": m, "seed": s, "overrides": {}, "noise": True, "group": "main"}
            for m in methods for s in range(seeds)]
    if sweeps and "eswn" in methods:
        for param, values in cfg.sweep.items():
            for v in values:
                if v == cfg.eswn[param]:
                    continue  # the default: reuse the main ESWN runs
                for s in range(min(seeds, cfg.sweep_seeds)):
                    jobs.append({"method": "eswn", "seed": s, "overrides": {param: v},
                                 "noise": False, "group": "sweep", "param": param, "value": v})
    # longest first: ESWN before the baselines
    return sorted(jobs, key=lambda j: j["method"] != "eswn")


def run_all(cfg: TrainConfig, jobs: List[Dict], data, workers: int, quiet: bool = False,
            on_result=None):
    """Runs jobs; on_result(result) is called in this process as each one finishes."""
    from tqdm import tqdm
    on_result = on_result or (lambda r: None)
    total = cfg.steps * len(jobs)
    bar = tqdm(total=total, desc="train steps", unit="step", disable=quiet, file=sys.stdout,
               mininterval=2.0)
    results = []
    if workers <= 1:
        class _Q:
            def put(self, k):
                bar.update(k)
        _init_worker(data, cfg, _Q())
        for j in jobs:
            results.append(_worker(j))
            on_result(results[-1])
            bar.set_postfix_str(f"jobs {len(results)}/{len(jobs)}")
    else:
        ctx = mp.get_context("spawn")
        q = ctx.Queue()
        with ctx.Pool(workers, initializer=_init_worker, initargs=(data, cfg, q)) as pool:
            pend = [pool.apply_async(_worker, (j,), callback=on_result) for j in jobs]
            while True:
                try:
                    bar.update(q.get(timeout=0.5))
                except queue.Empty:
                    pass
                done = sum(p.ready() for p in pend)
                bar.set_postfix_str(f"jobs {done}/{len(jobs)}", refresh=False)
                if done == len(pend):
                    break
            results = [p.get() for p in pend]
            while not q.empty():
                bar.update(q.get())
    bar.close()
    return results


# --------------------------------------------------------------------------- checkpoint
JOBS_FILE = "jobs.jsonl"


def _job_key(job: Dict) -> str:
    return json.dumps(_jsonable(job), sort_keys=True)


def _run_tag(cfg: TrainConfig, seeds: int) -> str:
    """What a stored job must match to be reused: the config and the seed count, but not where
    it ran (device, threads), so that jobs a GPU run finished can be reported on a CPU."""
    c = _jsonable(cfg)
    for k in ("device", "threads"):
        c.pop(k, None)
    return json.dumps({"config": c, "seeds": seeds}, sort_keys=True)


def load_jobs(path: str, tag: str) -> Dict[str, Dict]:
    """Finished jobs of jobs.jsonl recorded under this tag, by job key (later lines win; a
    line cut off mid-write, as by a kill, is skipped)."""
    done: Dict[str, Dict] = {}
    if not os.path.exists(path):
        return done
    with open(path) as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get("tag") == tag:
                done[_job_key(rec["result"]["job"])] = rec["result"]
    return done


class JobLog:
    """Appends each finished job to jobs.jsonl, flushed at once."""

    def __init__(self, path: str, tag: str, fresh: bool):
        self.path, self.tag = path, tag
        if fresh and os.path.exists(path):
            os.remove(path)

    def __call__(self, result: Dict) -> None:
        line = json.dumps({"tag": self.tag, "result": _jsonable(result)})
        with open(self.path, "a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())


# --------------------------------------------------------------------------- aggregation
def _ms(vals):
    v = np.array([x for x in vals if x == x], dtype=float)
    if len(v) == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "n": int(len(v))}


def aggregate(results: List[Dict], cfg: TrainConfig) -> Dict:
    main = [r for r in results if r["job"]["group"] == "main"]
    agg: Dict = {"main": {}, "noise": {}, "sweep": {}}
    for m in METHODS:
        rs = [r for r in main if r["job"]["method"] == m]
        if not rs:
            continue
        agg["main"][m] = {s: {k: _ms([r["test"][s][k] for r in rs]) for k in rs[0]["test"][s]}
                          for s in SPLITS}
        agg["main"][m]["train_s"] = _ms([r["train_s"] for r in rs])
        if "noise" in rs[0]:
            agg["noise"][m] = {sig: {k: _ms([r["noise"][sig][k] for r in rs])
                                     for k in ("IR", "NFMR", "n_pred")}
                               for sig in rs[0]["noise"]}
    eswn_main = [r for r in main if r["job"]["method"] == "eswn"]
    if eswn_main and cfg.sweep:
        for param, values in cfg.sweep.items():
            rows = {}
            for v in values:
                if v == cfg.eswn[param]:
                    rs = [r for r in eswn_main if r["job"]["seed"] < cfg.sweep_seeds]
                else:
                    rs = [r for r in results if r["job"]["group"] == "sweep"
                          and r["job"]["param"] == param and r["job"]["value"] == v]
                if rs:
                    rows[str(v)] = {s: {k: _ms([r["test"][s][k] for r in rs])
                                        for k in ("IR", "NFMR", "n_pred")} for s in SPLITS}
            agg["sweep"][param] = rows
    return agg


# --------------------------------------------------------------------------- report
def _f(d, pct=True):
    if d["n"] == 0:
        return "n/a"
    s = 100.0 if pct else 1.0
    return f"{d['mean'] * s:.1f} ± {d['std'] * s:.1f}"


def markdown(agg: Dict, cfg: TrainConfig, seeds: int, wall_s: float) -> str:
    L = []
    dc = cfg.data
    L.append(f"# Matcher quality study (config `{cfg.name}`)\n")
    L.append(f"Synthetic non-rigid partial pairs: N = M = {dc.n_points} points, "
             f"{dc.n_train} train pairs, {dc.n_test} test pairs per split, sensor noise "
             f"{dc.noise}, rotation <= {dc.max_rot_deg} deg. Extractor DGCNN "
             f"{cfg.widths} -> C = {cfg.feat_channels}, trained jointly with each matcher: "
             f"{cfg.optimizer} lr {cfg.lr}, {cfg.steps} steps, batch {cfg.batch}. ESWN {cfg.eswn}. "
             f"Sinkhorn: {cfg.sinkhorn_iters} log-domain iterations with a dustbin. "
             f"IR/NFMR tolerance tau = {cfg.tau} (shape radius 1); predictions = mutual argmax "
             f"matches. Mean ± std over {seeds} seeds (percent). Total wall time "
             f"{wall_s / 60:.1f} min.\n")
    L.append("## Main results\n")
    L.append("| Method | high NFMR | high IR | low NFMR | low IR | low #pred | train s |")
    L.append("|---|---|---|---|---|---|---|")
    for m, a in agg["main"].items():
        L.append(f"| {LABELS[m]} | {_f(a['match']['NFMR'])} | {_f(a['match']['IR'])} | "
                 f"{_f(a['lomatch']['NFMR'])} | {_f(a['lomatch']['IR'])} | "
                 f"{_f(a['lomatch']['n_pred'], False)} | {_f(a['train_s'], False)} |")
    L.append("\n## CorrNet3D Corr (per-point argmax, tolerance = fraction of the diameter)\n")
    tols = [f"Corr@{t:g}" for t in cfg.corr_tols]
    L.append("| Method | split | " + " | ".join(tols) + " |")
    L.append("|---|---|" + "---|" * len(tols))
    for m, a in agg["main"].items():
        for s in SPLITS:
            L.append(f"| {LABELS[m]} | {s} | " + " | ".join(_f(a[s][t]) for t in tols) + " |")
    if agg["noise"]:
        sig = list(next(iter(agg["noise"].values())).keys())
        for k in ("IR", "NFMR"):
            L.append(f"\n## Noise robustness: {k} vs sigma (same low-overlap cloud on both sides, "
                     f"Gaussian noise of sigma x RMS added to the source features)\n")
            L.append("| Method | " + " | ".join(f"σ={s}" for s in sig) + " |")
            L.append("|---|" + "---|" * len(sig))
            for m, a in agg["noise"].items():
                L.append(f"| {LABELS[m]} | " + " | ".join(_f(a[s][k]) for s in sig) + " |")
    if agg["sweep"]:
        L.append(f"\n## ESWN hyper-parameters (Table 4, sized down; {cfg.sweep_seeds} seed(s) "
                 f"per point, others at defaults)\n")
        L.append("| Setting | low NFMR | low IR | high NFMR | high IR |")
        L.append("|---|---|---|---|---|")
        if "sinkhorn" in agg["main"]:
            a = agg["main"]["sinkhorn"]
            L.append(f"| Sinkhorn (all seeds) | {_f(a['lomatch']['NFMR'])} | {_f(a['lomatch']['IR'])} "
                     f"| {_f(a['match']['NFMR'])} | {_f(a['match']['IR'])} |")
        names = {"radius": "r", "layers": "L", "split": "D_s"}
        for param, rows in agg["sweep"].items():
            for v, a in rows.items():
                L.append(f"| {names.get(param, param)} = {v} | {_f(a['lomatch']['NFMR'])} | "
                         f"{_f(a['lomatch']['IR'])} | {_f(a['match']['NFMR'])} | {_f(a['match']['IR'])} |")
    return "\n".join(L) + "\n"


def plots(agg: Dict, results: List[Dict], cfg: TrainConfig, out: str) -> List[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    files = []
    colors = {"dual_softmax": "tab:blue", "sinkhorn": "tab:orange", "eswn": "tab:green"}
    # Corr curves
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, s in zip(axes, SPLITS):
        for m, a in agg["main"].items():
            mu = np.array([a[s][f"Corr@{t:g}"]["mean"] for t in cfg.corr_tols]) * 100
            sd = np.array([a[s][f"Corr@{t:g}"]["std"] for t in cfg.corr_tols]) * 100
            ax.plot(cfg.corr_tols, mu, "o-", color=colors[m], label=LABELS[m])
            ax.fill_between(cfg.corr_tols, mu - sd, mu + sd, color=colors[m], alpha=0.2)
        ax.set(title=SPLITS[s], xlabel="tolerant error (fraction of diameter)", ylabel="Corr (%)")
        ax.grid(alpha=0.3)
    axes[0].legend()
    files.append(_save(fig, out, "corr.png"))
    # noise
    if agg["noise"]:
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, k in zip(axes, ("IR", "NFMR")):
            for m, a in agg["noise"].items():
                sig = [float(x) for x in a]
                mu = np.array([v[k]["mean"] for v in a.values()]) * 100
                sd = np.array([v[k]["std"] for v in a.values()]) * 100
                ax.plot(sig, mu, "o-", color=colors[m], label=LABELS[m])
                ax.fill_between(sig, mu - sd, mu + sd, color=colors[m], alpha=0.2)
            ax.set(title=f"noise robustness ({k})", xlabel="sigma (x feature RMS, source side)",
                   ylabel=f"{k} (%)")
            ax.grid(alpha=0.3)
        axes[0].legend()
        files.append(_save(fig, out, "noise.png"))
    # sweep
    if agg["sweep"]:
        fig, axes = plt.subplots(1, len(agg["sweep"]), figsize=(4 * len(agg["sweep"]), 3.6))
        axes = np.atleast_1d(axes)
        for ax, (param, rows) in zip(axes, agg["sweep"].items()):
            xs = list(rows)
            for k, st in (("IR", "o-"), ("NFMR", "s--")):
                mu = [rows[x]["lomatch"][k]["mean"] * 100 for x in xs]
                sd = [rows[x]["lomatch"][k]["std"] * 100 for x in xs]
                ax.errorbar(range(len(xs)), mu, yerr=sd, fmt=st, capsize=3, label=f"low {k}")
            ax.set_xticks(range(len(xs)), xs)
            ax.set(title=f"ESWN {param}", ylabel="%")
            ax.grid(alpha=0.3)
        axes[0].legend()
        files.append(_save(fig, out, "sweep.png"))
    # loss curves
    fig, ax = plt.subplots(figsize=(6, 4))
    for r in results:
        if r["job"]["group"] != "main":
            continue
        m = r["job"]["method"]
        y = np.convolve(r["loss"], np.ones(10) / 10, mode="valid") if len(r["loss"]) >= 10 else r["loss"]
        ax.plot(y, color=colors[m], alpha=0.7,
                label=LABELS[m] if r["job"]["seed"] == 0 else None)
    ax.set(xlabel="step", ylabel="training loss (own objective)", title="training loss")
    ax.grid(alpha=0.3)
    ax.legend()
    files.append(_save(fig, out, "loss.png"))
    return files


def _save(fig, out, name):
    path = os.path.join(out, name)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return path


def _jsonable(o):
    if dataclasses.is_dataclass(o):
        return _jsonable(dataclasses.asdict(o))
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return o


def main(argv=None) -> Dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.quality", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", choices=sorted(CONFIGS), default="cpu")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", default=os.path.join("benchmarks", "out", "quality"))
    ap.add_argument("--workers", type=int, default=None,
                    help="parallel jobs (default: 2 on CPU; on GPU 6 processes share the card)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--no-sweeps", action="store_true")
    ap.add_argument("--steps", type=int, default=None, help="override the training steps")
    ap.add_argument("--quiet", action="store_true")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true",
                      help="reuse the finished jobs of OUT/jobs.jsonl, run the rest")
    mode.add_argument("--report-only", action="store_true",
                      help="tables and plots from OUT/jobs.jsonl alone, no training")
    args = ap.parse_args(argv)
    cfg = CONFIGS[args.config]()
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, steps=args.steps)
    if cfg.device == "cuda":
        import torch
        if not torch.cuda.is_available():
            print("no CUDA device: running the gpu config on CPU", file=sys.stderr)
            cfg = dataclasses.replace(cfg, device="cpu")
    workers = args.workers if args.workers is not None else (
        min(6, max(1, (os.cpu_count() or 2) // 2)) if cfg.device == "cuda"
        else min(2, os.cpu_count() or 1))
    methods = tuple(m for m in args.methods.split(",") if m)
    for m in methods:
        if m not in METHODS:
            ap.error(f"unknown method {m!r}")
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    data = make_dataset(cfg.data)
    ov = {s: [p["overlap"] for p in data[s]] for s in data}
    if not args.quiet:
        print(f"data: {len(data['train'])} train / {len(data['match'])} high / "
              f"{len(data['lomatch'])} low-overlap pairs in {time.time() - t0:.1f}s; mean "
              f"overlap high {np.mean(ov['match']):.2f}, low {np.mean(ov['lomatch']):.2f}")
    jobs = make_jobs(cfg, args.seeds, methods, not args.no_sweeps)
    jobs_path = os.path.join(args.out, JOBS_FILE)
    tag = _run_tag(cfg, args.seeds)
    done = load_jobs(jobs_path, tag) if (args.resume or args.report_only) else {}
    kept = [done[_job_key(j)] for j in jobs if _job_key(j) in done]
    unfinished = [j for j in jobs if _job_key(j) not in done]
    todo = [] if args.report_only else unfinished
    if args.report_only and not kept:
        ap.error(f"--report-only: no finished job of this configuration in {jobs_path}")
    if not args.quiet and (args.resume or args.report_only):
        print(f"{jobs_path}: {len(kept)} of {len(jobs)} jobs finished earlier; "
              f"running {len(todo)}")
    log = JobLog(jobs_path, tag, fresh=not (args.resume or args.report_only))
    results = kept + (run_all(cfg, todo, data, workers, args.quiet, on_result=log) if todo else [])
    wall = time.time() - t0
    agg = aggregate(results, cfg)
    md = markdown(agg, cfg, args.seeds, wall)
    if len(results) < len(jobs):  # --report-only: the unfinished jobs never ran
        missing = sorted({f"{j['method']} seed {j['seed']}" + (f" {j['param']}={j['value']}"
                                                                if j["group"] == "sweep" else "")
                          for j in unfinished})
        md = (f"**Partial report: {len(results)} of {len(jobs)} jobs finished** (missing: "
              + "; ".join(missing) + "). Means and spreads are over the runs present.\n\n" + md)
    with open(os.path.join(args.out, "results.md"), "w") as f:
        f.write(md)
    files = plots(agg, results, cfg, args.out)
    payload = {"config": cfg, "seeds": args.seeds, "workers": workers, "wall_s": wall,
               "jobs": {"planned": len(jobs), "reported": len(results), "reused": len(kept)},
               "overlap": {s: {"mean": float(np.mean(v)), "min": float(np.min(v)),
                               "max": float(np.max(v))} for s, v in ov.items()},
               "aggregate": agg, "runs": results, "plots": files}
    with open(os.path.join(args.out, "results.json"), "w") as f:
        json.dump(_jsonable(payload), f, indent=1)
    if not args.quiet:
        print(md)
        print(f"wrote {args.out}/results.md, results.json, " + ", ".join(os.path.basename(p) for p in files))
    return payload


if __name__ == "__main__":
    main()
