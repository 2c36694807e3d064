"""Run a sweep's runs on a local process pool or a Ray cluster, streaming each result to disk as it finishes.

The output folder holds ``sweep.json`` (the sweep as run: spec, base scenario, hash), ``results.jsonl`` (one
line per finished run, appended and flushed as it arrives: a killed sweep loses no finished run), the scenario
of every run under ``runs/`` (``pbvic sim`` runs it again) and the report.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from pbvic.config import ConfigError

from .runner import empty_result, job_for, run_job
from .spec import Sweep, draw_run

__all__ = ["SweepDir", "read_results", "run_local", "run_sweep"]


class SweepDir:
    """The files of one sweep's output folder."""

    def __init__(self, out: str | Path):
        self.root = Path(out)
        self.sweep = self.root / "sweep.json"
        self.results = self.root / "results.jsonl"
        self.runs = self.root / "runs"

    def scenario_path(self, index: int) -> Path:
        return self.runs / f"{index:04d}.toml"


def read_results(path: Path) -> dict[int, dict]:
    """The finished runs in ``results.jsonl`` by index (a line cut short by a kill is ignored: it is run again)."""
    out: dict[int, dict] = {}
    if not path.exists():
        return out
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(r, dict) and isinstance(r.get("index"), int):
            out[r["index"]] = r
    return out


def _prepare(sweep: Sweep, d: SweepDir, resume: bool) -> dict[int, dict]:
    d.root.mkdir(parents=True, exist_ok=True)
    if d.sweep.exists():
        old = json.loads(d.sweep.read_text(encoding="utf-8"))
        if not resume:
            raise ConfigError(f"--out {d.root}: holds a sweep already ({old.get('source')}): add --resume to "
                              f"continue it, or choose another --out")
        if old.get("hash") != sweep.hash:
            raise ConfigError(f"--resume: {d.root} holds a different sweep ({old.get('source')}, hash "
                              f"{old.get('hash')}; this one is {sweep.hash}): the runs would not match")
        done = read_results(d.results)
        _rewrite_results(d.results, done)  # drop a line a kill cut short, so appends start on a fresh line
        return done
    tmp = d.sweep.with_suffix(".tmp")
    tmp.write_text(json.dumps(sweep.to_dict(), indent=1), encoding="utf-8")
    os.replace(tmp, d.sweep)
    return {}


def _rewrite_results(path: Path, done: dict[int, dict]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in done.values()), encoding="utf-8")
    os.replace(tmp, path)


def _write_scenario(d: SweepDir, index: int, scenario: dict) -> None:
    import tomli_w

    d.runs.mkdir(exist_ok=True)
    d.scenario_path(index).write_text(f"# run {index} of the sweep in {d.root}: pbvic sim reproduces it\n"
                                      + tomli_w.dumps(scenario), encoding="utf-8")


_STARTED = None  # in a worker: the queue on which it says which run it starts


def _worker_init(started) -> None:
    global _STARTED
    _STARTED = started
    os.environ.setdefault("MUJOCO_GL", "egl")


def _tracked(fn, job: dict) -> dict:
    _STARTED.put(job["index"])
    return fn(job)


def run_local(fn, jobs: list[dict], workers: int, on_result) -> None:
    """``fn(job)`` for the jobs on a pool of ``workers`` processes. A worker that dies (a crash below Python)
    breaks the pool: it is rebuilt and the runs that had started and not finished (each worker says which run
    it starts) are tried once more; a run under which a pool breaks twice is recorded as crashed. The runs
    still queued at a break are simply submitted again."""
    ctx = multiprocessing.get_context("spawn")  # fresh interpreters: no forked MuJoCo/EGL or thread state
    started_q = ctx.SimpleQueue()  # a put is written before it returns: a worker dying later loses nothing
    pending = list(jobs)
    breaks: dict[int, int] = {}
    while pending:
        started, finished = set(), set()
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                                 initargs=(started_q,)) as pool:
            futures = {pool.submit(_tracked, fn, j): j for j in pending}
            pending, orphans = [], []
            while futures:
                done, _ = wait(futures, return_when=FIRST_COMPLETED)
                for f in done:
                    job = futures.pop(f)
                    try:
                        result = f.result()
                    except BrokenProcessPool:
                        orphans.append(job)
                        continue
                    finished.add(job["index"])
                    on_result(result)
        while not started_q.empty():
            started.add(started_q.get())
        for job in orphans:
            i = job["index"]
            if i in started and i not in finished:  # it was running when the worker died: a suspect
                breaks[i] = breaks.get(i, 0) + 1
                if breaks[i] >= 2:
                    on_result(_died(job))
                    continue
            pending.append(job)
        if orphans:
            print("pbvic sweep: a worker process died; the pool is rebuilt and the runs it had in hand tried again",
                  file=sys.stderr)


def _died(job: dict) -> dict:
    return {"index": job["index"], "seed": job["seed"], "values": job["values"], **empty_result("crashed"),
            "reason": "crashed: the worker process died (twice)", "wall_time_s": float("nan")}


def run_sweep(sweep: Sweep, out: str | Path, runs: int | None = None, workers: int | None = None,
              ray_address: str | None = None, resume: bool = False, progress: bool = True) -> dict[int, dict]:
    """Run ``runs`` (default the sweep's) runs not yet in ``out`` and return every finished run by index."""
    d = SweepDir(out)
    n = int(runs if runs is not None else sweep.spec.runs)
    if n < 1:
        raise ConfigError(f"--runs: expected at least 1 run, got {n}")
    done = _prepare(sweep, d, resume)
    draws = [draw_run(sweep, i) for i in range(n) if i not in done]
    for dr in draws:
        _write_scenario(d, dr.index, dr.scenario)
    jobs = [job_for(dr, sweep) for dr in draws]
    bar = _bar(n, len(done), sum(not r.get("success") for r in done.values()), progress)
    with d.results.open("a", encoding="utf-8") as f:
        def on_result(r: dict) -> None:
            f.write(json.dumps(r) + "\n")
            f.flush()
            os.fsync(f.fileno())
            done[r["index"]] = r
            if bar is not None:
                bar.failed += 0 if r.get("success") else 1
                bar.set_postfix_str(f"failed {bar.failed}", refresh=False)
                bar.update(1)

        t0 = time.perf_counter()
        if jobs and ray_address is not None:
            from .ray_pool import run_on_ray  # RayUnavailable (the CLI: exit 1) if nothing answers

            by_index = {j["index"]: j for j in jobs}

            def on_ray_result(r: dict) -> None:
                if "status" not in r:  # the task failed in Ray itself (its worker died twice)
                    job = by_index[r["index"]]
                    r = {"index": job["index"], "seed": job["seed"], "values": job["values"],
                         **empty_result("crashed"), "reason": f"crashed: {r.get('error')}", "wall_time_s": float("nan")}
                on_result(r)

            run_on_ray(ray_address, run_job, jobs, on_ray_result)
        elif jobs:
            run_local(run_job, jobs, max(1, int(workers or os.cpu_count() or 1)), on_result)
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    meta = {"runs": n, "ran_now": len(jobs), "wall_time_s": wall, "workers": workers or os.cpu_count(),
            "backend": f"ray {ray_address}" if ray_address else "local"}
    (d.root / "last_invocation.json").write_text(json.dumps(meta, indent=1), encoding="utf-8")
    return {i: done[i] for i in sorted(done) if i < n}


def _bar(total: int, initial: int, failed: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    bar = tqdm(total=total, initial=initial, desc="sweep", unit="run", smoothing=0.1, mininterval=1.0,
               file=sys.stderr)
    bar.failed = failed
    bar.set_postfix_str(f"failed {failed}")
    return bar
