"""`dexsac compare`: train every (algo, seed) run of one experiment, on local workers or Ray, then report.

Every run is an ordinary run directory, DIR/runs/<algo>-seed<k>/, made by `dexsac.train.train`
from one `TrainConfig` template (same env, observations, budget and evaluations), so
`dexsac eval` reads each one. DIR also holds::

    DIR/compare.json   the settings; a rerun with other settings in DIR is refused
    DIR/results.json   settings, one row per run (time to solve or null, what it spent, its curve), summary
    DIR/summary.md     the table (dexsac.compare.report)
    DIR/curves.png     success rate against robot hours and against wall-clock
    DIR/.lock          held while a compare runs there

A rerun of an interrupted compare resumes: finished runs are reused, runs with a complete
checkpoint continue from it, the rest start again.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import shutil
import signal
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from dexsac import allocator, rundir
from dexsac.agents import ALGORITHMS
from dexsac.compare.report import (
    build_results,
    count,
    criterion,
    read_curve,
    run_name,
    run_result,
    write_report,
)
from dexsac.config import TrainConfig, load_run_config, resume_mismatches
from dexsac.errors import DexsacError
from dexsac.settings import check_fields, require
from dexsac.signals import handlers

# TrainConfig fields that are each run's own, not the experiment's.
PER_RUN = ("algo", "seed", "out", "resume", "progress", "stop_at_success", "stop_at_return")
# Where the runs compute, not what: a rerun may change them, as `dexsac train --resume` may.
HARDWARE = ("device", "torch_threads")


@dataclass
class CompareConfig:
    """Settings of one time-to-solve experiment. Every field is a `dexsac compare` flag of the same name."""

    algos: tuple[str, ...] = ("sac", "ppo")
    """algorithms to compare (see dexsac.agents.ALGORITHMS)"""
    seeds: int = 3
    """seeds per algorithm: runs use seeds 0 .. K-1"""
    out: str | None = None
    """compare directory (default: runs/compare-<env>-<obs>)"""
    threshold: float = 0.8
    """solved at the first evaluation whose success rate is at least this"""
    return_threshold: float | None = None
    """solved at the first evaluation whose mean return is at least this, instead (envs without success)"""
    stop_when_solved: bool = False
    """end each run at its first evaluation at the threshold (its time to solve is known; saves compute)"""
    extend: bool = False
    """allow a larger --steps or --seeds than DIR's compare.json holds: unsolved runs continue, new seeds start"""
    workers: int | None = None
    """runs at once (default local: cores // torch_threads; ray: as many as the cluster schedules)"""
    backend: Literal["local", "ray"] = "local"
    """where runs execute: local worker processes, or a Ray cluster (pip install 'dexsac[ray]')"""
    ray_address: str | None = None
    """Ray cluster address for ray.init (default: start a local Ray)"""
    train: TrainConfig = field(default_factory=TrainConfig)
    """what every run shares: env, obs, steps, evaluation schedule, ... (the `dexsac train` flags)"""

    def __post_init__(self) -> None:
        self.algos = tuple(self.algos)
        if self.out is None:
            self.out = os.path.join("runs", f"compare-{self.train.env.replace('/', '_')}-{self.train.obs}")

    def validate(self) -> None:
        """ValueError naming the first setting that cannot work."""
        require(bool(self.algos), "--algos needs at least one algorithm")
        for algo in self.algos:
            require(algo in ALGORITHMS, f"unknown algo {algo!r} in --algos; choose from {', '.join(ALGORITHMS)}")
        require(len(set(self.algos)) == len(self.algos), f"--algos names an algorithm twice: {' '.join(self.algos)}")
        check_fields(self, positive=("seeds", "workers"), fractions=("threshold",), finite=("return_threshold",))
        require(self.backend in ("local", "ray"), f"--backend must be local or ray, got {self.backend!r}")
        require(not self.ray_address or self.backend == "ray", "--ray-address needs --backend ray")
        require(not os.path.isfile(self.out), f"--out {self.out} is a file, not a directory")
        self.train.validate()

    def settings(self) -> dict:
        """What compare.json pins: every setting that changes what the runs compute or how they are judged."""
        own = {k: v for k, v in asdict(self).items() if k not in ("out", "workers", "backend", "ray_address", "extend", "train")}
        shared = {k: v for k, v in asdict(self.train).items() if k not in PER_RUN}
        return json.loads(json.dumps(own | shared, default=str))


def run_specs(cfg: CompareConfig, algo_configs: dict[str, Any]) -> dict[tuple[str, int], tuple]:
    """(algo, seed) -> (TrainConfig, algorithm settings) of each run: the template, with its algo, seed and dir."""
    specs = {}
    for algo in cfg.algos:
        for seed in range(cfg.seeds):
            run = replace(
                cfg.train, algo=algo, seed=seed, resume=False, progress=False,
                # Absolute: spawned and Ray workers need not share this process's working directory.
                out=str(Path(cfg.out).resolve() / "runs" / run_name(algo, seed)),
                stop_at_success=cfg.threshold if cfg.stop_when_solved and cfg.return_threshold is None else None,
                stop_at_return=cfg.return_threshold if cfg.stop_when_solved else None,
            )
            specs[algo, seed] = (run, algo_configs[algo])
    return specs


# ---------------------------------------------------------------------------- compare.json


def pinned_settings(cfg: CompareConfig, algo_configs: dict[str, Any]) -> dict:
    """compare.json's content: the experiment's settings and each algorithm's."""
    algos = {a: json.loads(json.dumps(asdict(algo_configs[a]))) for a in cfg.algos}
    return {"settings": cfg.settings(), "algo_configs": algos}


def check_compare_dir(out: Path, pinned: dict, extend: bool = False) -> dict:
    """Write DIR/compare.json and return what it now holds, or refuse when it records other settings.

    With `extend`, a larger step budget and more seeds are the differences allowed:
    compare.json then records them (and the old values under "extended"); every run
    that has not solved continues from its checkpoint, and the new seeds start.
    Another device or torch thread count is always allowed, and recorded under
    "hardware": the runs' minutes then mix the two.
    """
    path = out / "compare.json"
    if not path.exists():
        out.mkdir(parents=True, exist_ok=True)
        record = {"format_version": rundir.FORMAT_VERSION, "dexsac": rundir.dexsac_version(), **pinned,
                  "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        rundir.write_json(path, record)
        return record
    saved = rundir.read_json(path)
    rundir.check_format(saved, path)
    before, now, diffs = _differences(saved, pinned)
    moved = [n for n in diffs if n in HARDWARE]
    diffs = [n for n in diffs if n not in HARDWARE]
    growing = bool(diffs) and all(n in ("steps", "seeds") and now[n] > before[n] for n in diffs)
    if diffs and not (extend and growing):
        changes = "; ".join(f"{n} {before.get(n)!r} -> {now.get(n)!r}" for n in diffs)
        hint = " (add --extend to continue its runs with the larger budget or seeds)" if growing else ""
        raise DexsacError(f"{out} holds a compare with other settings ({changes}){hint}; "
                          "rerun with the settings in its compare.json to resume it, or choose another --out")
    at = {"at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    if diffs:
        saved["extended"] = saved.get("extended", []) + [
            {f"{edge}_{n}": value[n] for n in ("steps", "seeds") for edge, value in (("from", before), ("to", now))}
            | at
        ]
    if moved:
        saved["hardware"] = saved.get("hardware", []) + [{n: [before.get(n), now.get(n)] for n in moved} | at]
    if diffs or moved:
        saved |= pinned
        rundir.write_json(path, saved)
    return saved


def same_experiment(saved: dict, pinned: dict) -> bool:
    """Whether compare.json's content `saved` records the settings `pinned` (device and threads aside)."""
    return all(name in HARDWARE for name in _differences(saved, pinned)[2])


def _differences(saved: dict, pinned: dict) -> tuple[dict, dict, list[str]]:
    """compare.json's settings, the settings asked for now, and the names of those that differ."""
    # A setting added since compare.json was written reads as its default, as config.json's do.
    now = _flat(pinned)
    before = _flat(_defaults(list(pinned.get("algo_configs", {})))) | _flat(saved)
    return before, now, [n for n in list(now) + [n for n in before if n not in now] if before.get(n) != now.get(n)]


def _defaults(algos: list[str]) -> dict:
    """compare.json's content for every setting at its default."""
    return pinned_settings(CompareConfig(algos=tuple(algos)), {a: ALGORITHMS[a][0]() for a in algos if a in ALGORITHMS})


def _flat(pinned: dict) -> dict:
    """{"steps": 400, ..., "sac.lr": 3e-4, ...}: one name per setting, for a readable list of differences."""
    flat = dict(pinned.get("settings", {}))
    for algo, config in pinned.get("algo_configs", {}).items():
        flat.update({f"{algo}.{name}": value for name, value in config.items()})
    return flat


# ---------------------------------------------------------------------------- one run (in a worker)


def run_one(train_cfg: TrainConfig, algo_cfg) -> dict:
    """Train, resume or reuse the run `train_cfg.out`; returns its curve. Module-level: spawn and Ray pickle it.

    finished (its checkpoint at --steps, or stopped on solving): reused, once its settings match.
    with a complete checkpoint short of that:                     continued (resume).
    anything else (nothing to resume):                            cleared and started.
    """
    from dexsac.train import train

    run_dir = Path(train_cfg.out)
    trainer = _latest_trainer_state(run_dir)
    if trainer is not None and trainer["step"] > train_cfg.steps:
        raise DexsacError(f"{run_dir} holds {trainer['step']} steps, more than --steps {train_cfg.steps}")
    stops = train_cfg.stop_at_success is not None or train_cfg.stop_at_return is not None
    stopped = trainer is not None and stops and trainer.get("stopped", False)
    if trainer is not None and (trainer["step"] == train_cfg.steps or stopped):
        diffs = resume_mismatches(*load_run_config(run_dir), train_cfg, algo_cfg)
        if diffs:
            raise DexsacError(f"{run_dir} was trained with other settings: {'; '.join(diffs)}")
        status = "reused"
    else:
        if trainer is None and run_dir.exists():
            shutil.rmtree(run_dir)
        status = "resumed" if trainer is not None else "trained"
        run_dir.mkdir(parents=True, exist_ok=True)
        # The trainer prints a line per evaluation; with several runs at once that belongs in each run's log.
        with open(run_dir / "train.log", "a") as log, contextlib.redirect_stdout(log):
            train(replace(train_cfg, resume=trainer is not None), algo_cfg)
    return {"status": status, "curve": read_curve(run_dir)}


def _latest_trainer_state(run_dir: Path) -> dict | None:
    """trainer.json of the run's newest complete checkpoint, or None when there is none to resume."""
    if not (run_dir / "config.json").is_file():
        return None
    try:
        path, _ = rundir.find_checkpoint(run_dir)
    except DexsacError:
        return None
    return rundir.read_json(path / rundir.TRAINER_FILE)


# ---------------------------------------------------------------------------- local workers and Ray


def _init_worker(torch_threads: int) -> None:
    # Before torch is imported in the fresh (spawned) process, so OpenMP starts with this many threads.
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(torch_threads)
    allocator.keep_freed_memory()
    _whole_lines()
    # Between runs a worker ignores both: a stop is the compare's to order (_stop_runs), and the
    # run in progress sets its own handlers (dexsac.train.StopSignals).
    for stop in (signal.SIGINT, signal.SIGTERM):
        signal.signal(stop, signal.SIG_IGN)
    # A worker outliving a killed compare would keep writing its run while the rerun resumes it.
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()


def _whole_lines() -> None:
    """Write each stderr line in one piece, so that the workers' and the compare's lines never interleave.

    Under PYTHONUNBUFFERED, print() writes the text and its newline apart, and another process's line
    can land between them.
    """
    if hasattr(sys.stderr, "reconfigure"):
        sys.stderr.reconfigure(write_through=False, line_buffering=True)


def _exit_with_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(1.0)
    os._exit(1)


def available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def local_workers(cfg: CompareConfig, runs: int) -> int:
    """Workers for the local backend: workers x torch_threads <= cores, never more than the runs."""
    cpus, threads = available_cpus(), cfg.train.torch_threads
    if cfg.workers is None:
        return max(1, min(runs, cpus // threads))
    if cfg.workers * threads > cpus:
        raise ValueError(
            f"--workers {cfg.workers} x --torch-threads {threads} exceeds the {cpus} CPU cores here "
            "(oversubscribed runs slow each other down and skew wall-clock); lower one of them"
        )
    return min(cfg.workers, runs)


def _failure(exc: BaseException) -> dict:
    cause = getattr(exc, "cause", None) or exc  # RayTaskError wraps the run's own exception
    return {"error": f"{type(cause).__name__}: {' '.join(str(cause).split())[:300]}"}


def _execute(cfg: CompareConfig, specs: dict, workers: int, report) -> dict:
    """Run every spec on local workers; report(key, outcome) as each finishes. Returns key -> outcome."""
    print(f"compare: {count(len(specs), 'run')} in {Path(cfg.out) / 'runs'}, {count(workers, 'worker')} of "
          f"{count(cfg.train.torch_threads, 'torch thread')}", file=sys.stderr)
    return run_local(specs, workers, cfg.train.torch_threads, report)


def run_local(specs: dict, workers: int, torch_threads: int, report) -> dict:
    """`run_one(*spec)` for every spec, in order, `workers` at a time; report(key, outcome) as each ends.

    One worker runs them in this process; more, in spawned worker processes. A failed run's outcome is
    {"error": ...} and the others go on. Ctrl-C or SIGTERM ends the runs in progress with a checkpoint
    each (`_stop_runs`), starts no other, and raises KeyboardInterrupt.
    """
    outcomes: dict = {}
    if workers == 1:  # in this process: nothing to spawn, and a debugger sees the run
        for key, spec in specs.items():
            try:
                outcomes[key] = run_one(*spec)
            except Exception as exc:  # noqa: BLE001 - as in a worker: one failed run must not lose the others
                outcomes[key] = _failure(exc)
            report(key, outcomes[key])
        return outcomes
    context = multiprocessing.get_context("spawn")  # fork would copy torch's threads and GL state
    _whole_lines()
    queue, running = list(specs.items()), {}
    # SIGTERM raises KeyboardInterrupt here, as Ctrl-C does, so that a killed compare stops its runs in order.
    pool = ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker, initargs=(torch_threads,))
    with handlers({signal.SIGTERM: _interrupt}), pool:
        try:
            while queue or running:
                # One run per free worker, so that no run waits in the pool's queue when a stop comes.
                while queue and len(running) < workers:
                    key, spec = queue.pop(0)
                    running[pool.submit(run_one, *spec)] = key
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in finished:
                    key = running.pop(future)
                    try:
                        outcomes[key] = future.result()
                    except Exception as exc:  # noqa: BLE001 - one failed run must not lose the others
                        outcomes[key] = _failure(exc)
                    report(key, outcomes[key])
        except KeyboardInterrupt:
            _stop_runs(running)
            raise
    return outcomes


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _announce_stop(runs: int) -> None:
    print(f"compare: stopping; {count(runs, 'run')} in progress end with a checkpoint (Ctrl-C again: at once)",
          file=sys.stderr)


def _stop_runs(running: dict) -> None:
    """Ask the workers' runs to end with a checkpoint (SIGTERM: see dexsac.train.StopSignals) and wait for them.

    SIGTERM is sent again every few seconds: a run that had not yet set its handler ignored the first.
    """
    if not running:
        return
    _announce_stop(len(running))
    while not all(future.done() for future in running):
        for worker in multiprocessing.active_children():
            with contextlib.suppress(ProcessLookupError):
                os.kill(worker.pid, signal.SIGTERM)
        wait(running, timeout=5.0)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise DexsacError("--backend ray needs Ray, which is not installed: pip install 'dexsac[ray]'") from None
    return ray


def _execute_ray(cfg: CompareConfig, specs: dict, report) -> dict:
    ray = _import_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(address=cfg.ray_address) if cfg.ray_address else ray.init(include_dashboard=False)
    threads = cfg.train.torch_threads
    print(f"compare: {count(len(specs), 'run')} on Ray ({count(threads, 'CPU')} each), in {Path(cfg.out) / 'runs'}; "
          "a cluster's nodes must share that directory", file=sys.stderr)
    remote = ray.remote(num_cpus=threads)(run_one)
    limit = cfg.workers or len(specs)
    queue, refs, outcomes = list(specs.items()), {}, {}
    with handlers({signal.SIGTERM: _interrupt}):  # as in the local pool
        try:
            while queue or refs:
                while queue and len(refs) < limit:
                    key, spec = queue.pop(0)
                    refs[remote.remote(*spec)] = key
                finished, _ = ray.wait(list(refs), num_returns=1)
                key = refs.pop(finished[0])
                try:
                    outcomes[key] = ray.get(finished[0])
                except Exception as exc:  # noqa: BLE001
                    outcomes[key] = _failure(exc)
                report(key, outcomes[key])
        except KeyboardInterrupt:
            _stop_ray_runs(ray, refs)
            raise
        finally:
            if started:
                ray.shutdown()
    return outcomes


def _stop_ray_runs(ray, refs: dict) -> None:
    """Cancel the runs; Ray raises the cancel in a running task as a SIGINT, which StopSignals turns into a stop
    at the end of the step, with a checkpoint. Waits for them, so that ray.shutdown does not kill one mid-write."""
    if not refs:
        return
    _announce_stop(len(refs))
    for ref in refs:
        ray.cancel(ref)
    ray.wait(list(refs), num_returns=len(refs))


# ---------------------------------------------------------------------------- the experiment


def probe_env(cfg: CompareConfig) -> dict:
    """Make the env once before any run: a bad id or obs mode fails here, and the success signal is checked."""
    import numpy as np

    from dexsac.envs import make_env
    from dexsac.train import env_dt

    env = make_env(cfg.train.env, cfg.train.obs, **cfg.train.env_options())
    try:
        dt, dt_source = env_dt(env)
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.zeros(env.action_space.shape, env.action_space.dtype))
    finally:
        env.close()
    has_success = "is_success" in info
    if cfg.return_threshold is None and not has_success:
        raise DexsacError(
            f"{cfg.train.env} reports no is_success, so a success rate cannot be measured: "
            "pass --return-threshold R (solved at the first evaluation with mean return >= R)"
        )
    return {"id": cfg.train.env, "obs": cfg.train.obs, "dt": dt, "dt_source": dt_source, "has_success": has_success}


def _progress_line(done: int, total: int, key: tuple[str, int], outcome: dict, result: dict | None) -> str:
    head = f"[{done}/{total}] {key[0]} seed {key[1]}"
    if result is None:
        return f"{head}: FAILED: {outcome['error']}"
    if result["solved"]:
        text = (f"solved at step {result['steps_to_solve']} ({result['robot_hours_to_solve']:.3g} robot h, "
                f"{result['wall_minutes_to_solve']:.3g} min compute)")
    else:
        text = f"not solved within {result['final_step']} steps"
    return f"{head}: {text} [{outcome['status']}]"


def run_compare(cfg: CompareConfig, algo_configs: dict[str, Any] | None = None) -> Path:
    """Train (or resume, or reuse) every run of `cfg`, then write results.json, summary.md and curves.png."""
    from dexsac.train import package_versions

    cfg.validate()
    algo_configs = dict(algo_configs or {})
    foreign = sorted(set(algo_configs) - set(cfg.algos))
    require(not foreign, f"settings given for {', '.join(foreign)}, which is not in --algos {' '.join(cfg.algos)}")
    for algo in cfg.algos:
        algo_configs.setdefault(algo, ALGORITHMS[algo][0]())
        algo_configs[algo].validate()
    out = Path(cfg.out)
    specs = run_specs(cfg, algo_configs)
    if cfg.backend == "ray":
        _import_ray()  # a missing Ray is reported before any work is done
    workers = local_workers(cfg, len(specs)) if cfg.backend == "local" else None
    env_info = probe_env(cfg)
    pinned = pinned_settings(cfg, algo_configs)
    out.mkdir(parents=True, exist_ok=True)  # nothing above wrote anything: bad settings leave no directory
    metric, threshold = criterion(cfg.threshold, cfg.return_threshold)
    done = 0

    def report(key, outcome):
        nonlocal done
        done += 1
        result = run_result(*key, outcome["curve"], metric, threshold) if "curve" in outcome else None
        print(_progress_line(done, len(specs), key, outcome, result), file=sys.stderr, flush=True)

    with rundir.lock(out, "dexsac compare"):
        hardware = check_compare_dir(out, pinned, extend=cfg.extend).get("hardware", [])  # the minutes mix these
        outcomes = _execute_ray(cfg, specs, report) if cfg.backend == "ray" else _execute(cfg, specs, workers, report)
    failed = [f"{run_name(*key)}: {outcomes[key]['error']}" for key in specs if "error" in outcomes[key]]
    if failed:
        raise DexsacError(f"{len(failed)} of {len(specs)} runs failed ({'; '.join(failed)}); "
                          "finished runs are kept: rerun the same command to retry the others")
    results = build_results(pinned["settings"], pinned["algo_configs"], env_info,
                            {key: outcomes[key]["curve"] for key in specs})
    results["execution"] = {"backend": cfg.backend, "workers": cfg.workers, "ray_address": cfg.ray_address,
                            "runs": {run_name(*key): outcomes[key]["status"] for key in specs}}
    results["hardware"] = hardware
    results["versions"] = package_versions()
    results["written"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    write_report(results, out)
    return out
