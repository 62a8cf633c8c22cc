"""`ninode sweep` on Ray: the spec refuses bad input with one line; a 2-plant x 2-kind x 2-seed sweep on the local
engine writes certified controllers and the experiment's rows; a worker killed mid-trial is retried from its
checkpoint and Ctrl-C of the driver followed by the same command finishes the sweep, with the rows of the
uninterrupted run (J within 1e-9) and without redoing a finished trial."""
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml

from ninode_ros.files.controller_file import load_controller
from ninode_ros.sweeps.driver import RESULT_NAME, TRIALS_DIR, RayUnavailable, check_reachable, finished_row
from ninode_ros.sweeps.spec import MAX_TRIALS, SweepSpecError, load_spec
from ninode_ros.sweeps.trial import attempts
from ninode_ros.text import finite_json, refuse_constant
from plant_sim.plant_file import load_plant

from support import PARAMS, PLANT, REPO, run_cli

SWEEP_TIMEOUT = 600
# short settings: 12 gradient steps over 1 s rollouts, a checkpoint every 3 steps
TRAINING = {'steps': 12, 'warmup_steps': 2, 'horizon': 500, 'checkpoint_every': 3}
COMPARED = ('r', 'controller', 'J', 'q_final_ratio', 'params_file', 'seed', 'certified', 'certificate_margin',
            'plant', 'family', 'trial', 'key', 'steps', 'best_step', 'training')


def write_spec(folder: Path, **changes) -> Path:
    """A spec over two chains (the paper's, and one with heavier masses), ninode and linear_ni, seeds 0 and 1."""
    heavy = yaml.safe_load(PLANT.read_text())
    heavy['plant']['ros__parameters']['chain']['masses'] = [0.04, 0.02, 0.05]
    (folder / 'heavy_chain.yaml').write_text(yaml.safe_dump(heavy))
    doc = {'plants': [str(PLANT), 'heavy_chain.yaml'], 'kinds': ['ninode', 'linear_ni'], 'seeds': [0, 1],
           'r': [1.0], 'training': dict(TRAINING), **changes}
    path = folder / 'spec.yaml'
    path.write_text(yaml.safe_dump(doc))
    return path


def sweep_command(spec: Path, out: Path, *extra) -> list:
    return [sys.executable, '-m', 'ninode_ros.cli', 'sweep', str(spec), '--out', str(out), *map(str, extra)]


def rows(out: Path) -> list:
    return json.loads((out / 'results.json').read_text())


@pytest.fixture(scope='module')
def uninterrupted(tmp_path_factory):
    """The sweep run once, uninterrupted, on a local Ray instance with 2 workers: (spec, out folder, the run)."""
    folder = tmp_path_factory.mktemp('sweep')
    spec = write_spec(folder)
    result = subprocess.run(sweep_command(spec, folder / 'out', '--workers', 2), cwd=REPO, capture_output=True,
                            text=True, timeout=SWEEP_TIMEOUT)
    assert result.returncode == 0, result.stdout + result.stderr
    return spec, folder / 'out', result


# ------------------------------------------------------------------------------------------------ the spec
def test_the_grid_is_every_plant_kind_r_seed_and_listed_training_value(tmp_path):
    spec = load_spec(write_spec(tmp_path, r=[0.5, 1.0], training={**TRAINING, 'learning_rate': [0.02, 0.04]}))
    assert len(spec.trials) == 2 * 2 * 2 * 2 * 2
    assert len({t.key() for t in spec.trials}) == len(spec.trials)
    assert {dict(t.train_values)['learning_rate'] for t in spec.trials} == {0.02, 0.04}
    assert all(dict(t.train_values)['steps'] == 12 for t in spec.trials)


def test_a_diverged_trials_row_is_strict_json_and_reads_back_as_not_finite(tmp_path):
    """A trial whose loop diverged has J = inf: its result.json holds null (any JSON parser reads it, the project's
    own strict reader included), and a rerun reads the row back with J and |q(T)|/|q0| NaN, its other fields kept."""
    trial = load_spec(write_spec(tmp_path)).trials[0]
    row = {'key': trial.key(), 'J': math.inf, 'q_final_ratio': math.nan, 'certified': True, 'certificate_margin': 0.1,
           'nested': [1.0, -math.inf, {'x': math.nan}]}
    folder = tmp_path / 'out' / TRIALS_DIR / trial.name
    folder.mkdir(parents=True)
    (folder / RESULT_NAME).write_text(finite_json(row) + '\n')
    on_disk = json.loads((folder / RESULT_NAME).read_text(), parse_constant=refuse_constant)
    assert on_disk['J'] is None and on_disk['nested'] == [1.0, None, {'x': None}]
    again = finished_row(tmp_path / 'out', trial)
    assert math.isnan(again['J']) and math.isnan(again['q_final_ratio'])
    assert again['certified'] is True and again['certificate_margin'] == 0.1
    with pytest.raises(TypeError):
        finite_json({'array': object()})


def test_a_trial_key_changes_with_the_plant_file_content_not_its_name(tmp_path):
    spec = write_spec(tmp_path)
    before = {t.name: t.key() for t in load_spec(spec).trials}
    heavy = tmp_path / 'heavy_chain.yaml'
    doc = yaml.safe_load(heavy.read_text())
    doc['plant']['ros__parameters']['chain']['masses'] = [0.05, 0.02, 0.05]
    heavy.write_text(yaml.safe_dump(doc))
    after = load_spec(spec).trials
    changed = [t for t in after if t.key() not in before.values()]
    assert len(changed) == 4 and all(t.label == 'heavy_chain.yaml' for t in changed)
    assert all(before[t.name] == t.key() for t in after if t.label != 'heavy_chain.yaml')


@pytest.mark.parametrize('change, message', [
    ({'kinds': ['ninode', 'mpc']}, "kinds: 'mpc' is not one of"),
    ({'r': [0.0]}, 'r = 0.0: expected'),
    ({'r': [float('inf')]}, 'r = inf: expected'),
    ({'r': ['1']}, "r = '1': expected a number"),
    ({'seeds': [True]}, 'seeds = True: expected an integer'),
    ({'seeds': [2 ** 40]}, 'seeds = 1099511627776: expected'),
    ({'training': {'steps': 'many'}}, "training.steps = 'many': expected an integer"),
    ({'training': {'steps': 10 ** 12}}, 'training.steps = 1000000000000: expected'),
    ({'training': {'horizon': 0}}, 'training.horizon = 0: expected'),
    ({'training': {'learning_rate': float('nan')}}, 'training.learning_rate = nan'),
    ({'training': {'learning_rate': -1.0}}, 'training.learning_rate = -1.0'),
    ({'training': {'normaliser': 'max'}}, "normaliser = 'max'"),
    ({'training': {'sgd': 1}}, "unknown training field 'sgd'"),
    ({'training': {'member_cvar': 0.5}}, 'member_cvar: only for families'),
    ({'training': {'nominal_weight': 0.5}}, 'nominal_weight: only for families'),
    ({'training': {'steps': []}}, 'training.steps: an empty list'),
    ({'training_per_kind': {'mpc': {}}}, 'training_per_kind: expected a mapping'),
    ({'ninode_variant': 'fast'}, "ninode_variant = 'fast'"),
    ({'plants': ['missing.yaml']}, 'plants:'),
    ({'plants': [str(PARAMS / 'ninode_3mass_r1.yaml')]}, 'plants:'),
    ({'plants': []}, 'plants: expected a non-empty list'),
    ({'plants': [str(PLANT), str(PLANT)]}, 'the same trial'),
    ({'speed': 'max'}, "unknown key(s) ['speed']"),
    ({'seeds': list(range(MAX_TRIALS // 4 + 1))}, f'more than {MAX_TRIALS}'),
])
def test_a_bad_spec_is_refused_with_one_line_naming_the_key(tmp_path, change, message):
    with pytest.raises(SweepSpecError) as error:
        load_spec(write_spec(tmp_path, **change))
    assert message in str(error.value) and '\n' not in str(error.value)


@pytest.mark.parametrize('text', ['- a list\n', 'a: &x [1]\nb: *x\n', 'plants: [\n', '\xff\xfe'])
def test_a_spec_that_is_not_a_mapping_or_not_yaml_exits_2_with_one_line(tmp_path, text):
    spec = tmp_path / 'spec.yaml'
    spec.write_bytes(text.encode('latin-1'))
    result = run_cli('sweep', spec, '--out', tmp_path / 'out')
    assert result.returncode == 2, result.stderr
    assert result.stderr.count('\n') == 1 and result.stderr.startswith('ninode sweep: error:'), result.stderr
    assert not (tmp_path / 'out').exists()


@pytest.mark.parametrize('flags, message', [(('--workers', 0), '--workers 0'), (('--retries', -1), '--retries -1'),
                                             (('--workers', 2, '--address', 'h:1'), '--workers is for the local')])
def test_bad_flags_exit_2_with_one_line(tmp_path, flags, message):
    result = run_cli('sweep', write_spec(tmp_path), '--out', tmp_path / 'out', *flags)
    assert result.returncode == 2 and message in result.stderr and result.stderr.count('\n') == 1, result.stderr


def test_an_unreachable_cluster_exits_2_with_one_line(tmp_path):
    result = run_cli('sweep', write_spec(tmp_path), '--out', tmp_path / 'out', '--address', '127.0.0.1:9',
                     timeout=SWEEP_TIMEOUT)
    assert result.returncode == 2, result.stdout + result.stderr
    assert "cannot join the Ray cluster at '127.0.0.1:9'" in result.stderr and result.stderr.count('\n') == 1


# ------------------------------------------------------------------------------------------------ sweeps on Ray
@pytest.mark.slow
def test_a_two_plant_two_kind_two_seed_sweep_writes_certified_controllers_and_the_rows(uninterrupted, tmp_path):
    spec, out, _ = uninterrupted
    trials = load_spec(spec).trials
    got = rows(out)
    assert [row['trial'] for row in got] == [t.name for t in trials]        # every trial, in grid order
    assert {(row['plant'], row['controller'], row['seed']) for row in got} == {
        (p, k, s) for p in (str(PLANT), 'heavy_chain.yaml') for k in ('ninode', 'linear_ni') for s in (0, 1)}
    for row, trial in zip(got, trials):
        assert row['certified'] is True and row['certificate_margin'] > 0, row
        assert row['steps'] == 12 and row['resumed_from_step'] == 0 and row['J'] > 0
        plant = load_plant(trial.plant_file)
        params, metadata = load_controller(out / row['params_file'], plant=plant)   # only if certified for it
        assert params.kind == row['controller'] and metadata['extra']['sweep_trial'] == row['trial']
        assert metadata['certificate'].margin == pytest.approx(row['certificate_margin'], rel=1e-12)
    seeds = {row['seed']: row['J'] for row in got if row['controller'] == 'ninode' and row['plant'] == str(PLANT)}
    assert seeds[0] != seeds[1]                                              # the seed is the initialisation's
    summary = (out / 'results.md').read_text()
    assert '8 of 8 trials finished' in summary and (out / 'sweep.png').stat().st_size > 10_000

    again = subprocess.run(sweep_command(spec, out, '--workers', 2), cwd=REPO, capture_output=True, text=True,
                           timeout=SWEEP_TIMEOUT)
    assert again.returncode == 0, again.stdout + again.stderr
    assert '8 trials: 8 finished earlier (kept), 0 to run' in again.stdout
    assert rows(out) == got
    assert all(len(attempts(out / TRIALS_DIR / t.name)) == 1 for t in trials)


def wait_for(condition, timeout: float, what: str, process=None):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        if process is not None and process.poll() is not None:
            raise AssertionError(f'the sweep ended (rc {process.returncode}) before {what}: '
                                 + process.stdout.read() + process.stderr.read())
        time.sleep(0.05)
    raise AssertionError(f'timed out waiting for {what}')


def checkpointed_unfinished_trial(out: Path, trials):
    """(trial, pid of the worker running it) once a trial has a checkpoint past step 0 and no result yet."""
    for trial in trials:
        folder = out / TRIALS_DIR / trial.name
        if (folder / 'checkpoint.npz').exists() and not (folder / RESULT_NAME).exists():
            started = attempts(folder)
            if started:
                return trial, started[-1]['pid']
    return None


def running(pid: int) -> bool:
    """Whether process pid exists and is not a zombie."""
    try:
        return Path(f'/proc/{pid}/stat').read_text().rpartition(')')[2].split()[0] != 'Z'
    except (OSError, IndexError):
        return False


def ctrl_c_mid_trial(spec: Path, out: Path, trials, engine=('--workers', 1), sent=signal.SIGINT):
    """Signal `sent` (Ctrl-C's SIGINT unless told) to the sweep's driver once a trial has finished and another one is
    training (so that the driver is in its loop: trials after the first take ~1 s in a warm worker, faster than a
    loaded driver may look). Asserts the one-line exit 130 (nothing else on standard error) and that the worker
    which was training stops within 10 s; returns the driver's output."""
    returncode, stdout, stderr, (_, pid) = disturbed_sweep(
        spec, out, lambda: any((out / TRIALS_DIR / t.name / RESULT_NAME).exists() for t in trials)
        and checkpointed_unfinished_trial(out, trials), 'a finished trial and another one training',
        lambda _, driver: driver.send_signal(sent), timeout=120, engine=engine)
    assert returncode == 130, stdout + stderr
    lines = stderr.strip().splitlines()
    assert lines[-1].startswith('ninode sweep: interrupted:') and 'rerun the same command' in lines[-1], stderr
    assert 'Traceback' not in stderr and 'received' not in stderr, stderr      # Ray's "*** SIGTERM received" dump
    wait_for(lambda: not running(pid), 10, f'the worker {pid} to stop after Ctrl-C')
    return stdout + stderr


def assert_rows_equal(got: list, reference: list) -> None:
    """The rows of two runs of one spec agree: the same trials in the same order, J and the certificates within
    1e-9 (deterministic training), every other deterministic field equal."""
    assert [row['trial'] for row in got] == [row['trial'] for row in reference]
    for row, ref in zip(got, reference):
        for field in COMPARED:
            if field in ('J', 'q_final_ratio', 'certificate_margin'):
                assert row[field] == pytest.approx(ref[field], rel=1e-9), (row['trial'], field)
            else:
                assert row[field] == ref[field], (row['trial'], field)


def disturbed_sweep(spec: Path, out: Path, condition, what: str, disturb, timeout: float = SWEEP_TIMEOUT,
                    engine=('--workers', 1)):
    """Run the sweep (on one local worker unless `engine` names other flags) as a process group of its own, wait
    until condition() gives a value, call disturb(value, driver), and let the driver finish: (returncode, stdout,
    stderr, value). Whatever is left of the process group after `timeout` is killed."""
    driver = subprocess.Popen(sweep_command(spec, out, *engine), cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        value = wait_for(condition, SWEEP_TIMEOUT, what, driver)
        disturb(value, driver)
        stdout, stderr = driver.communicate(timeout=timeout)
        return driver.returncode, stdout, stderr, value
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
            driver.wait()


@pytest.mark.slow
def test_a_worker_killed_mid_trial_is_retried_from_its_checkpoint_with_the_same_rows(uninterrupted, tmp_path):
    spec, reference_out, _ = uninterrupted
    trials = load_spec(spec).trials
    out = tmp_path / 'out'
    returncode, stdout, stderr, (killed, pid) = disturbed_sweep(
        spec, out, lambda: checkpointed_unfinished_trial(out, trials), 'a checkpoint of an unfinished trial',
        lambda found, driver: os.kill(found[1], signal.SIGKILL))      # the Ray worker process running that trial
    assert returncode == 0, stdout + stderr
    retried = attempts(out / TRIALS_DIR / killed.name)
    assert len(retried) == 2 and retried[1]['pid'] != pid and retried[1]['resumed_from_step'] > 0, retried
    got = rows(out)
    assert next(row for row in got if row['trial'] == killed.name)['resumed_from_step'] > 0
    assert_rows_equal(got, rows(reference_out))
    assert all(len(attempts(out / TRIALS_DIR / t.name)) == 1 for t in trials if t.name != killed.name)


@pytest.mark.slow
def test_ctrl_c_then_the_same_command_finishes_without_redoing_a_trial(uninterrupted, tmp_path):
    spec, reference_out, _ = uninterrupted
    trials = load_spec(spec).trials
    out = tmp_path / 'out'
    ctrl_c_mid_trial(spec, out, trials)
    partial = rows(out)
    assert 1 <= len(partial) < len(trials)
    started = {t.name: len(attempts(out / TRIALS_DIR / t.name)) for t in trials}

    again = subprocess.run(sweep_command(spec, out, '--workers', 1), cwd=REPO, capture_output=True, text=True,
                           timeout=SWEEP_TIMEOUT)
    assert again.returncode == 0, again.stdout + again.stderr
    assert f'{len(trials)} trials: {len(partial)} finished earlier (kept), {len(trials) - len(partial)} to run' \
        in again.stdout
    for row in partial:
        assert len(attempts(out / TRIALS_DIR / row['trial'])) == started[row['trial']]      # not started again
    assert_rows_equal(rows(out), rows(reference_out))


@pytest.mark.slow
def test_sigterm_stops_the_sweep_as_ctrl_c_does(tmp_path):
    """`kill` (or a job scheduler's stop) is SIGTERM: the same one line and exit 130 as Ctrl-C, the trials finished
    kept; before, Ray's signal handler printed a stack dump of every thread, which read as a crash."""
    spec = write_spec(tmp_path)
    out = tmp_path / 'out'
    ctrl_c_mid_trial(spec, out, load_spec(spec).trials, sent=signal.SIGTERM)
    assert len(rows(out)) >= 1


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(('127.0.0.1', 0))
        return probe.getsockname()[1]


def stop_ray_head(head: subprocess.Popen, marker: str) -> None:
    """Stop a `ray start --head --block` process group, then anything of that cluster still alive (its processes
    name `marker`, the cluster's own temporary folder, on their command lines)."""
    if head.poll() is None:
        os.killpg(head.pid, signal.SIGTERM)
        try:
            head.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
            head.wait()
    for proc in Path('/proc').iterdir():
        try:
            if proc.name.isdigit() and marker.encode() in (proc / 'cmdline').read_bytes():
                os.kill(int(proc.name), signal.SIGKILL)
        except (OSError, ProcessLookupError):
            pass


@pytest.mark.slow
def test_a_sweep_joins_a_running_cluster_and_gives_the_local_engines_row(uninterrupted, tmp_path):
    """`ray start --head` on loopback (a one-node cluster, as the README starts one), then `ninode sweep --address`:
    the trial runs in a worker of that cluster (its log is in the cluster's folder), and its row equals the local
    engine's for the same trial (so the cluster's workers compute in float64 too). Ctrl-C of a second sweep on the
    cluster stops the worker that was training (the job ends with the driver) and leaves the cluster up."""
    big_spec, reference_out, _ = uninterrupted
    spec = write_spec(tmp_path, plants=[str(PLANT)], kinds=['linear_ni'], seeds=[0])
    port = free_port()
    ray_dir = tempfile.mkdtemp(prefix='ninode_ray_', dir='/tmp')      # short: Ray's socket paths must fit 107 bytes
    log_path = tmp_path / 'ray_start.log'
    log = log_path.open('w')
    head = subprocess.Popen([str(Path(sys.executable).parent / 'ray'), 'start', '--head', '--block',
                             f'--port={port}', '--node-ip-address=127.0.0.1', '--num-cpus=1',
                             '--include-dashboard=false', '--disable-usage-stats', f'--temp-dir={ray_dir}'],
                            cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)

    def head_listens() -> bool:
        if head.poll() is not None:
            raise AssertionError(f'ray start exited with {head.returncode}: {log_path.read_text()}')
        try:
            check_reachable(f'127.0.0.1:{port}', timeout_s=1)
            return True
        except RayUnavailable:
            return False

    try:
        wait_for(head_listens, 120, 'the Ray head')
        result = subprocess.run(sweep_command(spec, tmp_path / 'out', '--address', f'127.0.0.1:{port}'), cwd=REPO,
                                capture_output=True, text=True, timeout=SWEEP_TIMEOUT)
        assert result.returncode == 0, result.stdout + result.stderr
        got = rows(tmp_path / 'out')
        worker_pid = attempts(tmp_path / 'out' / TRIALS_DIR / got[0]['trial'])[0]['pid']
        logs = [path.name for path in Path(ray_dir).glob('session_*/logs/worker-*')]
        assert any(name.endswith((f'-{worker_pid}.out', f'-{worker_pid}.err')) for name in logs), (worker_pid, logs)
        ctrl_c_mid_trial(big_spec, tmp_path / 'interrupted', load_spec(big_spec).trials,
                         engine=('--address', f'127.0.0.1:{port}'))
        assert head.poll() is None, log_path.read_text()
    finally:
        stop_ray_head(head, ray_dir)
        log.close()
        shutil.rmtree(ray_dir, ignore_errors=True)
    reference = [row for row in rows(reference_out) if row['trial'] == got[0]['trial']]
    assert len(got) == 1 and len(reference) == 1, (got, rows(reference_out))
    assert_rows_equal(got, reference)


# ------------------------------------------------------------------------------------------------ one CPU per worker
CLAIM = ('import os, sys, time; from ninode_ros.sweeps.cores import claim_core; cpu = claim_core(sys.argv[1]); '
         'print(cpu, sorted(os.sched_getaffinity(0)), flush=True); time.sleep(float(sys.argv[2]))')


def test_workers_claim_different_cpus_and_a_dead_workers_cpu_is_free_again(tmp_path):
    cpus = sorted(os.sched_getaffinity(0))
    holders = [subprocess.Popen([sys.executable, '-c', CLAIM, str(tmp_path), '30'], stdout=subprocess.PIPE, text=True)
               for _ in cpus]
    try:
        claimed = [int(p.stdout.readline().split(' ', 1)[0]) for p in holders]
        assert sorted(claimed) == cpus                   # each holder got a CPU of its own
        late = subprocess.run([sys.executable, '-c', CLAIM, str(tmp_path), '0'], capture_output=True, text=True)
        assert late.stdout.split(' ', 1)[0] == 'None'    # every CPU held: left unpinned
        holders[0].kill()
        holders[0].wait()
        again = subprocess.run([sys.executable, '-c', CLAIM, str(tmp_path), '0'], capture_output=True, text=True)
        cpu, affinity = again.stdout.split(' ', 1)
        assert int(cpu) == claimed[0] and json.loads(affinity) == [claimed[0]]    # pinned to the freed CPU
    finally:
        for p in holders:
            p.kill()
            p.wait()
