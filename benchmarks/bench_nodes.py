"""Benchmarks of the ROS nodes as processes (prints figures; asserts nothing).

    .venv/bin/python benchmarks/bench_nodes.py [--controller params/<trained>.yaml] [--steps 5000] [--seconds 10]
                                               [--hosts-only] [--repeats 2]

0. the ceiling: a bare rclpy ping-pong of the same message types and QoS between two processes (ping_pong.py), n
   positions per message, before the lockstep runs and after them;
1. lockstep steps/s: plant + controller, and plant + controller + recorder (the `ninode session` set-up), N steps;
   wall time from unpausing the plant until it exits; each also as a ratio to the mean of the two ceilings.
2. controller tick compute time p50/p99: measured inside the node around the compiled step (the controller's exit
   summary), from the lockstep run.
3. the recorder's CPU per step in a realtime session at the plant's rate (plant + controller + recorder);
4. realtime on-time rate at 500 Hz and 1 kHz (plant timestep = controller period, real_time_factor 1) for --seconds
   each, at normal priority and, where allowed, with the plant and the controller under `chrt -f 50`. Release j of
   the controller's steady-clock timer is on time if a tick starts and publishes its command before release j+1
   (a release without a tick is late).
5. the same session on one host and on three (--separate-hosts: each node in a network namespace of its own,
   ros.virtual_hosts; root only): lockstep steps/s with the recorder and realtime 500 Hz on-time rate, the two
   set-ups alternated --repeats times so that both see the same machine. --hosts-only runs this part alone.
Targets: tick p99 <= 150 us; >= 99.5 % on time at 500 Hz (normal priority); >= 99.9 % at 1 kHz with chrt; lockstep
>= 1500 steps/s, plant + controller >= 0.8 of the ceiling and plant + controller + recorder >= 0.7 of it.
Without --controller a certified NINODE (random initialisation, default config) is generated for the paper's plant.
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ping_pong import ping_pong  # noqa: E402   (benchmarks/ping_pong.py)

from ninode_ros.ros.env import claim_free_domain, default_domain_id, node_executable, ros_environment  # noqa: E402
from ninode_ros.ros.session import (  # noqa: E402
    SESSION_HOSTS,
    SessionProcesses,
    node_commands,
    plant_controller_topics,
)
from ninode_ros.ros.virtual_hosts import VirtualHosts, unavailable_reason  # noqa: E402


def generated_controller(folder: Path, plant_file: Path) -> Path:
    from ninode_ros.model.jax_config import configure_jax
    configure_jax()
    from ninode_ros.files import controller_file
    from ninode_ros.model import controllers
    from plant_sim.chain import load_chain
    from plant_sim.dynamics import plant_eta
    chain = load_chain(plant_file)
    path = folder / 'ninode_random.yaml'
    controller_file.save_controller(path, controllers.init_controller('ninode', {'n': chain.n}, 0, plant_eta(chain)),
                               plant=chain)
    return path


def plant_with_timestep(folder: Path, plant_file: Path, timestep: float) -> Path:
    import dataclasses

    from plant_sim.chain import load_chain, save_chain
    path = folder / f'plant_h{timestep:g}.yaml'
    save_chain(dataclasses.replace(load_chain(plant_file), timestep=timestep), path)
    return path


def cpu_seconds(pid: int) -> float:
    """user + system CPU seconds of a live process (/proc/<pid>/stat)."""
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def run(label, folder, plant_file, controller_file, mode, steps, timestep, domain_id, record=False, prefix=None,
        hosts=None):
    """One session on ROS_DOMAIN_ID `domain_id` (held by this process), on this host or each node on one of
    `hosts` (VirtualHosts named after the nodes); returns (steps per wall second, the controller's summary dict, CPU
    us per step per node)."""
    log_dir = folder / label
    env = ros_environment(domain_id=domain_id, log_dir=log_dir)
    if hosts is not None:
        env = hosts.environment(env)
        prefix = {node: hosts.command_prefix(node) + list((prefix or {}).get(node, [])) for node in SESSION_HOSTS}
    exes = {node: node_executable(node, env=env) for node in ('plant', 'controller', 'recorder')}
    mcap = log_dir / 'session.mcap' if record else None
    commands = node_commands(exes, plant_file, controller_file, mcap, mode, steps * timestep, rate_hz=1.0 / timestep,
                             prefix=prefix)
    session = SessionProcesses(commands, env, log_dir, topics=None if record else plant_controller_topics())
    cpu = {}
    try:
        session.start()
        session.wait_until_connected(300)
        before = {node: cpu_seconds(proc.pid) for node, proc in session.procs.items()}
        reaped_before = resource.getrusage(resource.RUSAGE_CHILDREN)
        wall = session.run_plant(steps / 20 + 120)      # reaps the plant only
        reaped = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu['plant'] = reaped.ru_utime + reaped.ru_stime - reaped_before.ru_utime - reaped_before.ru_stime \
            - before['plant']
        for node, proc in session.procs.items():
            if node != 'plant':
                cpu[node] = cpu_seconds(proc.pid) - before[node]
    finally:
        codes = session.stop()
    if any(code not in (0, None) for code in codes.values()):
        raise RuntimeError(f'{label}: exit codes {codes}; logs in {log_dir}')
    return steps / wall, session.controller_summary(), {node: 1e6 * c / steps for node, c in cpu.items()}


def cpu_text(cpu: dict) -> str:
    return 'CPU per step: ' + ', '.join(f'{node} {us:.0f} us' for node, us in sorted(cpu.items()))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--plant', type=Path, default=REPO / 'params' / 'plant_3mass.yaml')
    parser.add_argument('--controller', type=Path)
    parser.add_argument('--steps', type=int, default=5000, help='lockstep steps (default 5000)')
    parser.add_argument('--seconds', type=float, default=10.0, help='realtime seconds per run (default 10)')
    parser.add_argument('--no-chrt', action='store_true')
    parser.add_argument('--hosts-only', action='store_true', help='only part 5: one host against three')
    parser.add_argument('--repeats', type=int, default=2, help='part 5: runs of each set-up (default 2)')
    args = parser.parse_args()
    os.environ.pop('ROS_DOMAIN_ID', None)
    chrt_ok = not args.no_chrt and subprocess.run(['chrt', '-f', '50', 'true'], capture_output=True).returncode == 0
    # one domain for every run, held for the benchmark's lifetime (a lock file: no session, test or other benchmark
    # on this machine takes it meanwhile), as `ninode session` holds its own
    domain_id, domain_lock = claim_free_domain(default_domain_id())
    with domain_lock, tempfile.TemporaryDirectory(prefix='bench_nodes_') as tmp:
        folder = Path(tmp)
        controller = args.controller or generated_controller(folder, args.plant)
        from plant_sim.chain import load_chain
        chain = load_chain(args.plant)
        h, n = chain.timestep, chain.n
        print(f'controller {controller.name}; {os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.2f} '
              '(figures scale with the load other processes put on the machine)')
        if args.hosts_only:
            return separate_hosts(folder, args, controller, h, domain_id)
        ping_pong_env = ros_environment(domain_id=domain_id, log_dir=folder / 'ping_pong')
        ceilings = [ping_pong(ping_pong_env, n, args.steps)]
        rate, summary, cpu = run('lockstep', folder, args.plant, controller, 'lockstep', args.steps, h, domain_id)
        rate_rec, _, cpu_rec = run('lockstep_rec', folder, args.plant, controller, 'lockstep', args.steps, h,
                                   domain_id, record=True)
        ceilings.append(ping_pong(ping_pong_env, n, args.steps))
        ceiling = (ceilings[0][0] + ceilings[1][0]) / 2
        print(f'ceiling (ping-pong, n = {n}):         {ceiling:7.0f} round trips/s (before {ceilings[0][0]:.0f}, after '
              f'{ceilings[1][0]:.0f}); CPU per round trip: ' + ', '.join(
                  f'{side} {(ceilings[0][1][side] + ceilings[1][1][side]) / 2:.0f} us' for side in ('source', 'echo')))
        print(f'lockstep plant+controller:           {rate:7.0f} steps/s ({args.steps} steps) = '
              f'{rate / ceiling:.2f} of the ceiling   [target >= 1500 and >= 0.8]; {cpu_text(cpu)}')
        print(f'controller tick compute (lockstep):  p50 {1e6 * summary["compute_p50_s"]:5.0f} us, '
              f'p99 {1e6 * summary["compute_p99_s"]:5.0f} us, max {1e6 * summary["compute_max_s"]:5.0f} us '
              f'[target p99 <= 150 us]')
        print(f'lockstep plant+controller+recorder:  {rate_rec:7.0f} steps/s = {rate_rec / ceiling:.2f} of the '
              f'ceiling   [target >= 1500 and >= 0.7]; {cpu_text(cpu_rec)}')
        steps = round(args.seconds / h)
        _, s, cpu = run('rt_rec', folder, args.plant, controller, 'realtime', steps, h, domain_id, record=True)
        print(f'realtime {1 / h:4.0f} Hz + recorder:    on time {100 * s["on_time_fraction"]:7.3f} %; '
              f'{cpu_text(cpu)}   [target recorder <= 150 us]')
        for hz, target in ((500, '>= 99.5 % at normal priority'), (1000, '>= 99.9 % with chrt')):
            timestep = 1.0 / hz
            plant_file = args.plant if abs(timestep - h) < 1e-12 else plant_with_timestep(folder, args.plant, timestep)
            steps = round(args.seconds * hz)
            for priority in (['normal', 'chrt -f 50'] if chrt_ok else ['normal']):
                prefix = {'plant': ['chrt', '-f', '50'], 'controller': ['chrt', '-f', '50']} \
                    if priority != 'normal' else None
                _, s, _ = run(f'rt{hz}_{priority[:4]}', folder, plant_file, controller, 'realtime', steps, timestep,
                              domain_id, prefix=prefix)
                print(f'realtime {hz:4d} Hz, {priority:10s}:   on time {100 * s["on_time_fraction"]:7.3f} % '
                      f'({s["late_ticks"]} late of {s["releases"]} releases), compute p99 '
                      f'{1e6 * s["compute_p99_s"]:.0f} us   [target {target}]')
        if not chrt_ok:
            print('chrt -f 50 not permitted here: realtime runs at normal priority only')
        # part 5 in a fresh process: this one's earlier rclpy participants (parts 0-4, one host) leave it unable to
        # see nodes on the virtual hosts (measured: its graph probe saw none of them within 300 s, twice, while
        # --hosts-only in a new process connected at once)
        return subprocess.run([sys.executable, __file__, '--hosts-only', '--plant', str(args.plant), '--controller',
                               str(controller), '--steps', str(args.steps), '--seconds', str(args.seconds),
                               '--repeats', str(args.repeats)]).returncode


def separate_hosts(folder, args, controller, h, domain_id) -> int:
    """Part 5: one host against three, alternated."""
    reason = unavailable_reason()
    if reason:
        print(f'separate hosts: not measured ({reason})')
        return 0
    figures = {'one host': [], 'three hosts': []}
    with VirtualHosts(SESSION_HOSTS) as hosts:
        for repeat in range(args.repeats):
            for setup, on in (('one host', None), ('three hosts', hosts)):
                tag = f'{setup.replace(" ", "_")}_{repeat}'
                lockstep, _, _ = run(f'lock_{tag}', folder, args.plant, controller, 'lockstep', args.steps, h,
                                     domain_id, record=True, hosts=on)
                _, s, _ = run(f'rt_{tag}', folder, args.plant, controller, 'realtime', round(args.seconds / h), h,
                              domain_id, record=True, hosts=on)
                figures[setup].append((lockstep, s['on_time_fraction']))
                print(f'{setup:11s} (run {repeat + 1}): lockstep + recorder {lockstep:6.0f} steps/s; realtime '
                      f'{1 / h:.0f} Hz + recorder on time {100 * s["on_time_fraction"]:7.3f} %', flush=True)
    one, three = ([sum(v[i] for v in figures[k]) / len(figures[k]) for i in (0, 1)] for k in figures)
    print(f'three hosts / one host: lockstep {three[0] / one[0]:.3f}x ({three[0]:.0f} / {one[0]:.0f} steps/s), '
          f'realtime on time {100 * three[1]:.2f} % / {100 * one[1]:.2f} % (means of {args.repeats} runs each)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
