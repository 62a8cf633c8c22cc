"""The sweep driver: every unfinished trial of a spec as one Ray task, the results streamed into the output folder.

    DIR/results.json      the finished rows in grid order (the experiment's schema plus plant, trial, ...),
                          rewritten atomically as trials finish (at most every RESULTS_PERIOD_S, and at the end)
    DIR/results.md        the summary table (sweeps.report), DIR/sweep.png its figure
    DIR/params/<trial>.yaml   every trained controller (a ROS 2 parameter file, certificate included)
    DIR/trials/<trial>/   checkpoint.npz and attempts.jsonl (written by the trial), result.json (by the driver:
                          the trial is finished), error.txt (its last failure)
    DIR/jax_cache/<host>/  compiled XLA programs shared by the workers of a host (model.jax_config)

Ray is the engine. Without an address the driver starts a private local instance (`ray.init(address='local')`, so
it never joins a cluster by accident) with `workers` CPUs, one trial per CPU, and stops it at the end; with one it
joins that cluster and leaves it running. Where a host has more than one CPU, each worker pins itself to one
(sweeps.cores: two unpinned JAX processes on two cores were slower than one after the other).

Fault tolerance is Ray's task retry: a trial whose worker process dies is run again (up to `retries` times) and
resumes from its last checkpoint (sweeps.trial), so the sweep ends with the rows an uninterrupted run gives. A trial
that raises is not retried (training is deterministic: it would raise again); it is reported and the others go on.
A rerun of the same spec into the same folder keeps every finished trial (same key: sweeps.spec) and runs the rest,
resuming each from its checkpoint; that is what to do after Ctrl-C.

The checkpoints live in DIR, so on a cluster DIR must be a folder every node sees at the same path (NFS or similar),
and every node needs this package installed; without a shared DIR a retried trial starts from step 0 (same result,
more time).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import socket
import threading
import time
from pathlib import Path

import ray

from ninode_ros.sweeps import report
from ninode_ros.sweeps.cores import claim_core
from ninode_ros.sweeps.spec import SweepSpec, Trial
from ninode_ros.sweeps.trial import CACHE_DIR, run_trial
from ninode_ros.text import clip, finite_json

TRIALS_DIR = 'trials'
RESULT_NAME = 'result.json'
ERROR_NAME = 'error.txt'
RESULTS_PERIOD_S = 2.0
CONNECT_TIMEOUT_S = 5.0
# float64 from the worker's start: a task's arguments (controller weights as JAX arrays) are unpickled before the
# task can call configure_jax(), and JAX without x64 turns them into float32 (measured: a worker-trained controller's
# J differed from its file's in the 8th digit until this was set).
WORKER_ENVIRONMENT = {'env_vars': {'JAX_ENABLE_X64': 'True'}}


class SweepInterrupted(Exception):
    """Ctrl-C: the finished trials are on disk; the driver's Ray job ends on the way out, which stops the rest."""


class RayUnavailable(Exception):
    """The Ray cluster at the given address could not be joined (the message says why)."""


@dataclasses.dataclass
class SweepOutcome:
    """rows: every finished trial's row in grid order; kept: trials finished by an earlier run; ran: finished now;
    failed: {trial name: the error's one line}."""

    rows: list
    kept: int
    ran: int
    failed: dict


def trial_dir(out_dir, trial: Trial) -> Path:
    return Path(out_dir) / TRIALS_DIR / trial.name


def finished_row(out_dir, trial: Trial) -> dict | None:
    """The row of a trial an earlier run finished (its result.json, with this trial's key), else None. A J or
    |q(T)|/|q0| that was not finite is written as null (finite_json) and read back as NaN."""
    path = trial_dir(out_dir, trial) / RESULT_NAME
    try:
        row = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not (isinstance(row, dict) and row.get('key') == trial.key()):
        return None
    return {**row, **{name: math.nan for name in ('J', 'q_final_ratio') if row.get(name) is None}}


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(text)
    os.replace(tmp, path)


def _results_in_grid_order(spec: SweepSpec, rows: dict) -> list:
    return [rows[t.name] for t in spec.trials if t.name in rows]


def _start_ray(address: str | None, workers: int | None) -> None:
    os.environ.setdefault('RAY_USAGE_STATS_ENABLED', '0')     # no network calls home
    if address is None:
        ray.init(address='local', num_cpus=workers or os.cpu_count(), include_dashboard=False, log_to_driver=False,
                 _node_ip_address='127.0.0.1', configure_logging=False, runtime_env=WORKER_ENVIRONMENT)
        return
    check_reachable(address)
    try:
        ray.init(address=address, log_to_driver=False, configure_logging=False, runtime_env=WORKER_ENVIRONMENT)
    except (ConnectionError, RuntimeError, ValueError) as e:
        raise RayUnavailable(f'cannot join the Ray cluster at {address!r}: {clip(str(e), 200, one_line=True)}') \
            from None


def check_reachable(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> None:
    """RayUnavailable unless address is HOST:PORT with something accepting TCP connections there (ray.init would
    otherwise retry an unreachable head for minutes)."""
    host, _, port = address.rpartition(':')
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RayUnavailable(f'--address {clip(address, 80, one_line=True)!r}: expected HOST:PORT (the address '
                             '`ray start --head` prints)')
    try:
        socket.create_connection((host.strip('[]'), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise RayUnavailable(f'cannot join the Ray cluster at {address!r}: nothing answers there ({e.strerror or e})') \
            from None


class RayPool:
    """The engine: a Ray instance (a private local one with `workers` CPUs, or the cluster at `address`) that runs
    (function, arguments) tasks, one CPU each, a task whose worker dies run again up to `retries` times. Used as a
    context manager (Ray starts on entry and stops, or is left, on exit); `cpus` is what the instance has. Inside it
    SIGTERM is Ctrl-C (KeyboardInterrupt in the main thread): ray.init installs a C handler that answers SIGTERM
    with a stack dump of every thread, which read as a crash where `kill` or a job scheduler only asked the run to
    stop."""

    def __init__(self, address: str | None = None, workers: int | None = None, retries: int = 3):
        self.address, self.workers, self.retries = address, workers, retries
        self.cpus = 0
        self._task = None       # _worker_task as a Ray remote function (registered with Ray once)
        self._sigterm_before = None     # (the SIGTERM handler before __enter__,) while this pool holds SIGTERM

    def __enter__(self) -> RayPool:
        _start_ray(self.address, self.workers)
        if threading.current_thread() is threading.main_thread():
            before = signal.signal(signal.SIGTERM, signal.default_int_handler)
            self._sigterm_before = (signal.SIG_DFL if before is None else before,)
        self.cpus = int(ray.cluster_resources().get('CPU', 1))
        return self

    def __exit__(self, *exc) -> None:
        """Stop the job: a local instance is shut down with its workers; on a cluster the driver leaves, and Ray ends
        the job and kills its workers (measured: a worker in mid-task is gone within 1 s). This is how Ctrl-C stops
        the pending trials: ray.cancel(force=True) is not used, because force-cancelling a task whose reply is on the
        way aborts the driver inside Ray 2.61's core worker ("Tried to complete task that was not pending")."""
        ray.shutdown()
        if self._sigterm_before is not None:
            signal.signal(signal.SIGTERM, self._sigterm_before[0])
            self._sigterm_before = None

    def submit(self, function, *arguments):
        """Start function(*arguments) on a worker; returns the Ray object reference of its result. With more than
        one CPU, the worker first pins itself to a CPU of its own (sweeps.cores)."""
        if self._task is None:
            self._task = ray.remote(num_cpus=1, max_retries=self.retries, retry_exceptions=False)(_worker_task)
        return self._task.remote(self.cpus > 1, function, *arguments)

    def map(self, tasks) -> list:
        """The results of every (function, arguments) task, in order. A task's exception is raised here (its cause,
        not Ray's wrapper). Ctrl-C raises KeyboardInterrupt; leaving the pool then ends the job, which stops its
        tasks (see __exit__)."""
        refs = [self.submit(function, *arguments) for function, arguments in tasks]
        try:
            return ray.get(refs)
        except ray.exceptions.RayTaskError as e:
            cause = getattr(e, 'cause', None)
            raise (cause if isinstance(cause, Exception) else e) from None


def _worker_task(pin: bool, function, *arguments):
    """What a worker runs: function(*arguments), on a CPU of its own when pin (sweeps.cores)."""
    if pin:
        claim_core()
    return function(*arguments)


def run_sweep(spec: SweepSpec, out_dir, address: str | None = None, workers: int | None = None, retries: int = 3,
              log=print) -> SweepOutcome:
    """Run every trial of spec not finished in out_dir (module docstring) and write the outputs. Returns the
    outcome; SweepInterrupted on Ctrl-C (after cancelling the pending trials and writing what finished);
    RayUnavailable if the cluster at `address` cannot be joined."""
    out_dir = Path(out_dir)
    (out_dir / 'params').mkdir(parents=True, exist_ok=True)
    (out_dir / TRIALS_DIR).mkdir(exist_ok=True)
    rows = {t.name: row for t in spec.trials if (row := finished_row(out_dir, t)) is not None}
    kept = len(rows)
    todo = [t for t in spec.trials if t.name not in rows]
    log(f'{len(spec.trials)} trials: {kept} finished earlier (kept), {len(todo)} to run')
    failed: dict = {}
    last_write = 0.0

    def write_results(force: bool = False) -> None:
        nonlocal last_write
        if force or time.monotonic() - last_write >= RESULTS_PERIOD_S:
            _write_atomic(out_dir / 'results.json', finite_json(_results_in_grid_order(spec, rows)) + '\n')
            last_write = time.monotonic()

    write_results(force=True)
    if todo:
        with RayPool(address, workers, retries) as pool:
            cache = str(out_dir / CACHE_DIR)
            pending = {pool.submit(run_trial, t, str(trial_dir(out_dir, t)), cache): t for t in todo}
            try:
                while pending:
                    done, _ = ray.wait(list(pending), num_returns=1)
                    for ref in done:
                        trial = pending.pop(ref)
                        try:
                            output = ray.get(ref)
                        except ray.exceptions.RayError as e:
                            cause = getattr(e, 'cause', None) or e
                            failed[trial.name] = clip(f'{type(cause).__name__}: {cause}', 300, one_line=True)
                            (trial_dir(out_dir, trial) / ERROR_NAME).write_text(str(e) + '\n')
                            log(f'[{len(rows) + len(failed)}/{len(spec.trials)}] {trial.name}: FAILED '
                                f'({failed[trial.name]})')
                            continue
                        row = output['row']
                        _write_atomic(out_dir / row['params_file'], output['controller'])
                        _write_atomic(trial_dir(out_dir, trial) / RESULT_NAME, finite_json(row) + '\n')
                        rows[trial.name] = row
                        write_results()
                        log(f'[{len(rows) + len(failed)}/{len(spec.trials)}] {trial.name}: J = {row["J"]:.6g}, '
                            f'{_certified_text(row)}, {row["train_seconds"]:.1f} s'
                            + (f' (resumed at step {row["resumed_from_step"]})' if row['resumed_from_step'] else ''))
            except KeyboardInterrupt:
                write_results(force=True)
                raise SweepInterrupted(f'interrupted: {len(rows)} of {len(spec.trials)} trials finished (in '
                                       f'{out_dir / "results.json"}); rerun the same command to run the rest') \
                    from None
    ordered = _results_in_grid_order(spec, rows)
    write_results(force=True)
    report.write_report(out_dir, spec, ordered, failed)
    return SweepOutcome(ordered, kept, len(rows) - kept, failed)


def _certified_text(row: dict) -> str:
    if row['certified'] is None:
        return 'uncertified kind'
    return f'certified (margin {row["certificate_margin"]:.3g})' if row['certified'] else 'NOT certified'
