"""`ninode analyze`: report fields on real recorded sessions (lockstep and realtime side by side), checked against an
offline rollout of the same controller on the same plant, and the metrics on synthetic data with known answers."""
import json

import numpy as np
import pytest

from ninode_ros import cli
from ninode_ros.files.controller_file import load_controller
from ninode_ros.model import closed_loop, controllers, objective
from ninode_ros.model.certified_loop import lyapunov
from ninode_ros.model.ninode import STIFFNESS_SCALED
from ninode_ros.sessions.analysis import (
    W_MARGIN,
    W_TOLERANCE,
    analyze_session,
    convergence_fit,
    max_storage_increase,
    offline_storage_rise,
    session_cost,
    stamp_gaps,
    storage_tolerance,
    storage_trace,
    tick_timing,
)
from ninode_ros.sessions.reader import read_session
from ninode_ros.sessions.record import AnalysisError
from plant_sim.chain import load_chain, paper_chain
from plant_sim.dynamics import plant_arrays, plant_eta, plant_step, plant_stiffness
from plant_sim.plant_file import load_plant

from support import PARAMS, PLANT, rewrite

REPORT_FIELDS = ('J', 'q_final_ratio', 'convergence_rate', 'W_max_increase', 'late_ticks', 'dropped_messages',
                 'messages', 'duration_s')


@pytest.fixture(scope='module')
def report(tmp_path_factory, recorded):
    """The 2 s lockstep and 2 s realtime sessions of one ninode controller (conftest's recorded, shared with
    test_replay), analysed together."""
    out = tmp_path_factory.mktemp('analysis') / 'report'
    assert cli.main(['analyze', str(recorded['lockstep']), str(recorded['realtime']), '--out', str(out)]) == 0
    return {'out': out, 'document': json.loads((out / 'report.json').read_text()),
            'controller': recorded['controllers'][0], 'lockstep': recorded['lockstep'],
            'realtime': recorded['realtime']}


def test_report_has_every_field_for_both_sessions(report):
    sessions = report['document']['sessions']
    assert [s['mode'] for s in sessions] == ['lockstep', 'realtime']
    for s in sessions:
        for field in REPORT_FIELDS:
            assert isinstance(s[field], (int, float)) and np.isfinite(s[field]), (field, s[field])
        assert s['duration_s'] == pytest.approx(2.0)
        assert s['certified'] and s['controller_hash_matches'] and s['commands_reproduced']
        assert 0.0 < s['W_max_increase'] <= W_TOLERANCE and s['W_within_tolerance']
    lockstep = sessions[0]
    assert lockstep['dropped_messages'] == 0 and lockstep['measurements'] == 1001 and lockstep['commands'] == 1001
    topics = read_session(report['lockstep']).topics       # plus the plant's and the controller's report, once each
    reports = sum(len(topics[t]) for t in ('/plant/description', '/ninode_controller/report') if t in topics)
    assert reports == 2 and lockstep['messages'] == 6 * 1001 + reports
    markdown = (report['out'] / 'report.md').read_text()
    assert '[0] lockstep.mcap' in markdown and '[1] realtime.mcap' in markdown
    for name in report['document']['plots']:
        assert (report['out'] / name).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
        assert f'({name})' in markdown
    assert set(report['document']['plots']) == {'positions_forces.png', 'convergence.png', 'storage.png',
                                                'timing.png'}
    for s in sessions:      # nothing left out, nothing inconsistent; the plant that ran is the one certified
        assert s['rejected_total'] == 0 and s['rejected_messages'] == {} and s['file_problems'] == []
        assert s['stamps_backwards'] == 0 and s['conflicting_republished'] == 0 and s['incomplete'] is None
        assert s['plant_mismatch'] is None and s['certificate_failure'] is None and s['plant_step_problem'] is None
        if s['plant_report'] is None:
            assert s['plant_report_problem'] == 'no plant report recorded'
        else:
            assert s['plant_report']['content_hash'] == s['plant_content_hash'] and s['plant_report_problem'] is None


def test_lockstep_figures_equal_the_offline_rollout(report):
    """Lockstep is deterministic: J, |q_f|/|q_0|, the fitted rate and W from the recording equal an offline rollout
    (closed_loop.rollout) of the same controller on the same plant."""
    chain = load_chain(PLANT)
    arrays = plant_arrays(chain)
    params, _ = load_controller(report['controller'])
    q0, v0 = np.array(chain.initial_positions), np.array(chain.initial_velocities)
    traj = closed_loop.rollout_jit(params, arrays, q0, v0, n_steps=1000)
    summary = report['document']['sessions'][0]
    assert summary['J'] == pytest.approx(float(objective.cost(traj)), rel=1e-12)
    assert summary['q_final_ratio'] == pytest.approx(float(objective.q_final_ratio(traj, q0)), rel=1e-12)
    q = np.vstack([q0, traj.q])
    v = np.vstack([v0, traj.v])
    x2 = np.vstack([np.asarray(controllers.initial_state(params)), traj.x2])
    assert summary['convergence_rate'] == pytest.approx(convergence_fit(np.arange(1001) * chain.timestep, q)[0],
                                                        rel=1e-9)
    w = storage_trace(params, arrays, q, v, x2)
    assert w[0] == pytest.approx(float(lyapunov(params, arrays, q0, v0, x2[0])))
    assert summary['W0'] == pytest.approx(w[0], rel=1e-12) and summary['W_final'] == pytest.approx(w[-1], rel=1e-12)
    assert summary['W_max_increase'] == pytest.approx(max_storage_increase(w), rel=1e-9)


def test_realtime_timing_health(report):
    analysis = analyze_session(report['realtime'])
    s = analysis.summary
    assert s['tick_period_nominal_s'] == pytest.approx(0.002)
    assert s['late_ticks'] == int(np.sum(analysis.periods > 1.5 * 0.002))
    assert analysis.periods.size == s['commands'] - s['idle_ticks'] - 1
    assert analysis.latency.size == s['commands'] - s['idle_ticks'] - s['zero_force_ticks']
    assert np.all(analysis.latency > 0)
    assert s['latency_max_s'] >= s['latency_p50_s'] > 0


def test_storage_rise_separates_integration_error_from_energy_injection():
    """Under the certified controller W only oscillates (semi-implicit Euler); pumping energy into the plant with a
    velocity-proportional force makes W rise far beyond the tolerance."""
    chain = paper_chain(1.0)
    arrays = plant_arrays(chain)
    params = controllers.init_controller('linear_ni', {'n': 3}, 0, plant_eta(chain))
    q0, v0 = np.array(chain.initial_positions), np.zeros(3)
    x20 = controllers.initial_state(params)

    def run(pump):
        def policy(x2, q, v):
            x2_next, force = controllers.step(params, x2, q, None, chain.timestep)
            return x2_next, force + pump * arrays.masses * v
        traj = closed_loop.simulate(policy, x20, arrays, q0, v0, 1000)
        return storage_trace(params, arrays, np.vstack([q0, traj.q]), np.vstack([v0, traj.v]),
                             np.vstack([x20, traj.x2]))

    assert max_storage_increase(run(0.0)) <= W_TOLERANCE
    assert max_storage_increase(run(2.0)) > 4 * W_TOLERANCE


def test_the_w_tolerance_of_an_mjcf_arm_is_its_offline_loop_and_still_catches_energy_injection():
    """On the 3-link arm (M(q), Euler not symplectic) the sampled W of a certified loop rises by more than the chain's
    5 %: the tolerance is the offline loop's own rise + W_MARGIN, which the certified loop meets and a loop with energy
    pumped in (a force along the velocity) exceeds."""
    arm = load_plant(PARAMS / 'plant_arm_3link.yaml')
    arrays = plant_arrays(arm)
    config = {'n': arm.n, **STIFFNESS_SCALED}
    params = controllers.init_controller('ninode', config, 0, plant_eta(arm), plant_stiffness(arm))
    q0, v0 = np.array(arm.initial_positions), np.zeros(arm.n)
    x20 = controllers.initial_state(params)
    steps = 1000

    def rise(pump):
        def policy(x2, q, v):
            x2_next, force = controllers.step(params, x2, q, None, arm.timestep)
            return x2_next, force + pump * v
        traj = closed_loop.simulate(policy, x20, arrays, q0, v0, steps)
        return max_storage_increase(storage_trace(params, arrays, np.vstack([q0, traj.q]),
                                                  np.vstack([v0, traj.v]), np.vstack([x20, traj.x2])))

    offline = offline_storage_rise(params, arrays, q0, v0, steps)
    assert offline > W_TOLERANCE                       # the fixed 5 % would flag a certified controller
    assert rise(0.0) == pytest.approx(offline, rel=1e-12)
    assert storage_tolerance(offline) == pytest.approx(offline + W_MARGIN)
    assert rise(0.01) > 5 * storage_tolerance(offline)
    assert storage_tolerance(0.0) == W_TOLERANCE


def test_metrics_on_known_data():
    t = np.linspace(0.0, 2.0, 101)
    q = np.exp(0.3 - 1.7 * t)[:, None] * np.array([1.0, -2.0, 0.5])
    rate, intercept = convergence_fit(t, q)
    assert rate == pytest.approx(1.7) and intercept == pytest.approx(0.3 + np.log(np.linalg.norm([1.0, -2.0, 0.5])))
    assert max_storage_increase([10.0, 9.0, 9.8, 8.0, 8.5]) == pytest.approx(0.08)
    assert max_storage_increase([3.0, 2.0, 1.0]) == 0.0
    with pytest.raises(AnalysisError, match='W_0'):
        max_storage_increase([0.0, 1.0])
    assert stamp_gaps(np.array([0, 2, 4, 10, 12]) * 1_000_000, 0.002) == 2
    timing = tick_timing(np.array([0, 2, 4, 9, 11]) * 1_000_000, nominal_period=0.002)
    assert timing['late_ticks'] == 1 and timing['period_max_s'] == pytest.approx(0.005)
    q_next = np.ones((4, 3))
    forces = np.full((4, 3), 2.0)
    assert session_cost(q_next, 2 * q_next, forces) == pytest.approx(4 * (3 + 12) + 0.1 * 4 * 12)


def test_a_stamp_set_back_is_flagged_and_the_rest_analysed(report, tmp_path, ament_prefix):
    """A state stamped 0 in the middle of a lockstep session (a reset, a second plant) and a foreign command: the
    analysis still runs on the consistent messages and its summary flags both."""

    def change(messages):
        from rclpy.serialization import deserialize_message, serialize_message
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        states = [n for n, m in enumerate(messages) if m[0] == '/joint_states']
        commands = [n for n, m in enumerate(messages) if m[0] == '/ninode_controller/commands']
        reset = deserialize_message(messages[states[500]][3], JointState)
        reset.header.stamp.sec, reset.header.stamp.nanosec = 0, 0
        short = deserialize_message(messages[commands[700]][3], Float64MultiArray)
        short.data = [1.0]
        i, j = states[500], commands[700]
        out = list(messages)
        out.insert(j + 1, [out[j][0], out[j][1] + 1, out[j][2] + 1, serialize_message(short)])
        out.insert(i + 1, [out[i][0], out[i][1] + 1, out[i][2] + 1, serialize_message(reset)])
        return out

    path = rewrite(report['lockstep'], tmp_path / 'reset.mcap', change)
    out = tmp_path / 'report'
    assert cli.main(['analyze', str(path), '--out', str(out)]) == 0
    s = json.loads((out / 'report.json').read_text())['sessions'][0]
    assert s['stamps_backwards'] == 1 and 'stamps go backwards' in s['stamp_problems'][0]
    assert s['plant_step_problem'] is None          # the measurements kept are the plant's own
    assert s['rejected_messages'] == {'/ninode_controller/commands': 1} and 'data length 1' in s['rejected_reasons']
    assert s['mode'] == 'lockstep' and s['measurements'] == 1001 and s['commands'] == 1001
    assert s['commands_reproduced'] is False      # the verification fails on both; the metrics are the session's
    original = report['document']['sessions'][0]
    assert s['J'] == original['J'] and s['W_max_increase'] == original['W_max_increase']
    markdown = (out / 'report.md').read_text()
    assert 'stamps go backwards' in markdown and 'skipped' in markdown


def test_the_offline_loop_ticks_at_the_sessions_own_controller_step():
    """A realtime session at another rate_hz runs another loop: the offline W reference ticks the controller every
    k plant steps (force held between ticks) or k times per plant step, and equals rollout at the plant's own step;
    a step that is neither gives no offline reference (AnalysisError), never the plant-rate loop in its place."""
    arm = load_plant(PARAMS / 'plant_arm_3link.yaml')
    arrays = plant_arrays(arm)
    params = controllers.init_controller('ninode', {'n': arm.n, **STIFFNESS_SCALED}, 0, plant_eta(arm),
                                         plant_stiffness(arm))
    q0, v0, h = np.array(arm.initial_positions), np.zeros(arm.n), arm.timestep
    same = closed_loop.rollout_at_controller_step(params, arrays, q0, v0, 60, h)
    plain = closed_loop.rollout(params, arrays, q0, v0, 60)
    np.testing.assert_array_equal(np.asarray(same.q), np.asarray(plain.q))
    held = closed_loop.rollout_at_controller_step(params, arrays, q0, v0, 60, 3 * h)
    forces = np.asarray(held.force)
    np.testing.assert_array_equal(forces[1::3], forces[0::3])          # one tick, held for three plant steps
    np.testing.assert_array_equal(forces[2::3], forces[0::3])
    x2, q, v, expected = controllers.initial_state(params), q0, v0, []
    for k in range(60):                                                 # the same loop written out by hand
        if k % 3 == 0:
            x2, force = controllers.step(params, x2, q, None, 3 * h)
        q, v = plant_step(arrays, q, v, force)
        expected.append(np.asarray(q))
    np.testing.assert_allclose(np.asarray(held.q), np.array(expected), rtol=1e-12, atol=1e-14)
    fast = closed_loop.rollout_at_controller_step(params, arrays, q0, v0, 60, h / 2)
    np.testing.assert_array_equal(np.asarray(fast.q), np.asarray(closed_loop.rollout(params, arrays, q0, v0, 60,
                                                                                       substeps=2).q))
    assert offline_storage_rise(params, arrays, q0, v0, 300, controller_h=h) == \
        pytest.approx(offline_storage_rise(params, arrays, q0, v0, 300), rel=1e-12)
    with pytest.raises(AnalysisError, match='not a whole multiple or fraction'):
        offline_storage_rise(params, arrays, q0, v0, 300, controller_h=1.5 * h)
    with pytest.raises(AnalysisError, match='more than 1000 times shorter'):    # a recording's h = 1e-300: no hang
        offline_storage_rise(params, arrays, q0, v0, 300, controller_h=1e-300)
    with pytest.raises(AnalysisError, match='more than 1000 times longer'):
        offline_storage_rise(params, arrays, q0, v0, 300, controller_h=1e6 * h)
