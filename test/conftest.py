"""Shared test set-up: the fixtures several test modules use (their helpers are in support.py, which also configures
JAX for float64), an isolated ROS 2 environment for every process a test starts, and the ros/slow markers."""
import gc

import jax
import pytest

from ninode_ros import cli
from ninode_ros.files.controller_file import save_controller
from ninode_ros.model import controllers
from plant_sim.chain import load_chain
from plant_sim.dynamics import plant_eta, plant_stiffness

from support import PLANT, VENV, generated_controller, held_ros_env, record_session


@pytest.fixture(scope='module', autouse=True)
def compiled_code_freed_after_each_module():
    """Drop JAX's compiled executables when a test module ends. `make test` runs the whole suite in one process, and
    every compiled function keeps its code mapped (about three memory maps each, measured). The CI run of
    2026-12-18 aborted inside an XLA compilation in the last module (SIGABRT, no message) after ~900 tests.
    Later modules recompile what they use."""
    yield
    jax.clear_caches()
    gc.collect()


@pytest.fixture
def ros_env(tmp_path):
    """Environment for processes that start rclpy: loopback discovery, a ROS_DOMAIN_ID this test holds (lent to the
    processes it starts), logs in tmp_path (support.held_ros_env)."""
    with held_ros_env(tmp_path) as env:
        yield env


# Markers (registered in setup.cfg): `ros` -- the test starts ROS 2 processes (it uses one of these fixtures, which
# hold a domain or record sessions with node processes); `slow` -- set on the test itself (> 10 s of CPU).
# `make test-quick` runs `-m "not ros and not slow"`; `make test` (CI) runs everything.
ROS_FIXTURES = {'ros_env', 'recorded', 'report', 'perturbed_session'}
# Tests that start no ROS process but take about a second or more (compiling JAX, training, generated hostile
# cases): `pytest -m "not ros" --durations=0` on the 2-core machine, 2026-12-15. Parametrized tests by function.
SLOW_TESTS = {
    # 6-15 s on 2026-12-18 (plant families: a vmapped closed loop per test)
    'test/test_robustness.py::test_each_members_values_are_the_rollout_of_that_member',
    'test/test_robustness.py::test_members_outside_the_certificate_are_reported_apart',
    'test/test_robustness.py::test_a_controller_for_another_plant_size_is_refused',
    'test/test_plant_family.py::test_certify_family_refuses_a_controller_the_weakest_member_breaks',
    'test/test_plant_family.py::test_a_controller_certified_for_the_family_keeps_w_non_increasing_on_100_members',
    'test/test_family_training.py::test_the_batch_loss_is_the_risk_of_the_members_own_losses',
    'test/test_family_training.py::test_train_family_writes_a_controller_certified_for_every_member',
    # about 1.5 s or more on 2026-12-18 (added with the MJCF plants)
    'test/test_closed_loop.py::test_linearisation_is_the_jacobian_of_plant_step_at_the_origin',
    'test/test_tree_dynamics.py::test_mass_matrix_of_the_3_mass_chain_equals_mj_full_m',
    # about 2 s or more on 2026-12-17, a day this machine ran ~4x slower (the quick loop then took 70 s)
    'test/test_baselines.py::test_linear_ni_is_the_papers_linear_controller',
    'test/test_certificate.py::test_ninode_designed_for_a_stiffer_plant_fails_on_a_softer_one',
    'test/test_cli_certify.py::test_certify_lstm_has_no_certificate',
    'test/test_closed_loop.py::test_lqr_stabilises_and_its_cost_is_the_riccati_value_on_the_linear_chain',
    'test/test_controller_file.py::test_round_trip_is_exact',
    'test/test_controller_file.py::test_values_are_ros_parameter_types',
    'test/test_layers.py::test_mlp_shapes_and_linear_last_layer',
    'test/test_ninode.py::test_bad_configs_and_shapes_are_refused_naming_the_problem',
    'test/test_stiffness_scaled.py::test_w_is_positive_definite_with_the_scaled_bound',
    # 2026-12-15
    'test/test_analysis.py::test_storage_rise_separates_integration_error_from_energy_injection',
    'test/test_baselines.py::test_certified_baselines_are_stable_by_the_harness',
    'test/test_baselines.py::test_implicit_midpoint_dissipates_exactly_and_is_the_discrete_gradient',
    'test/test_baselines.py::test_linear_ni_dc_gain_bounded_for_any_weights',
    'test/test_baselines.py::test_lstm_controller',
    'test/test_baselines.py::test_negative_control_linear_controller_violating_the_dc_gain_condition',
    'test/test_baselines.py::test_negative_control_ppf_threshold_at_eta',
    'test/test_baselines.py::test_ppf_is_the_second_order_filter_bank',
    'test/test_certificate.py::test_lstm_has_no_certificate',
    'test/test_certificate.py::test_ninode_margin_is_one_minus_rho_for_any_weights',
    'test/test_cli_certify.py::test_certify_against_a_softer_plant_fails',
    'test/test_cli_certify.py::test_certify_as_a_subprocess',
    'test/test_cli_certify.py::test_init_then_certify_holds',
    'test/test_closed_loop.py::test_controller_substeps_integrate_the_controller_with_q_held',
    'test/test_closed_loop.py::test_linearisation_is_semi_implicit_euler',
    'test/test_closed_loop.py::test_open_loop_optimum_improves_on_lqr_on_the_nonlinear_chain',
    'test/test_closed_loop.py::test_open_loop_optimum_reaches_the_finite_horizon_riccati_optimum_on_the_linear_chain',
    'test/test_closed_loop.py::test_rollout_batch_and_remat_blocks_give_the_same_values_and_gradients',
    'test/test_closed_loop.py::test_rollout_matches_python_loop_over_step_and_plant_step',
    'test/test_hostile_files.py::test_hostile_plant_and_controller_files',
    'test/test_hostile_recordings.py::test_generated_hostile_recordings',
    'test/test_hostile_recordings.py::test_the_real_command_line_under_memory_and_time_limits',
    'test/test_hostile_recordings.py::test_verify_names_the_tick_of_a_nan_and_ignores_nothing',
    'test/test_layers.py::test_bilipnet_centered_is_exactly_zero_at_zero',
    'test/test_layers.py::test_bilipnet_jacobian_singular_values_inside_certified_bounds',
    'test/test_layers.py::test_cayley_has_orthonormal_columns_or_rows',
    'test/test_layers.py::test_cayley_orthonormal_for_any_matrix',
    'test/test_layers.py::test_monlipnet_lmi_monotonicity_and_lipschitz_bounds',
    'test/test_layers.py::test_plnet_is_a_sum_not_a_mean',
    'test/test_layers.py::test_plnet_zero_growth_and_pl_inequality',
    'test/test_ninode.py::test_closed_loop_jacobian_at_origin_is_hurwitz_for_many_random_weights',
    'test/test_ninode.py::test_discrete_gradient_step_decreases_phi_exactly',
    'test/test_ninode.py::test_exactly_dissipative_closed_loop_never_increases_w',
    'test/test_ninode.py::test_extra_input_z',
    'test/test_ninode.py::test_gradient_through_the_discrete_gradient_step',
    'test/test_ninode.py::test_hessian_of_w_at_origin_is_positive_definite_and_w_is_bounded_below',
    'test/test_ninode.py::test_integrators_converge_at_their_order',
    'test/test_ninode.py::test_jacobians_of_g_and_c_bar_inside_certified_bounds',
    'test/test_ninode.py::test_jitted_step_and_its_gradient',
    'test/test_ninode.py::test_prepared_controller_gives_the_same_results',
    'test/test_ninode.py::test_storage_output_and_field_vanish_exactly_at_the_origin',
    'test/test_ninode.py::test_structure_matrices_are_skew_and_dissipative_at_random_states_and_inputs',
    'test/test_ninode.py::test_vector_field_is_the_paper_form',
    'test/test_package_build.py::test_colcon_build_installs_ros2_run_layout',
    'test/test_controller_file.py::test_long_arrays_are_chunked',
    'test/test_plant.py::test_energy_is_nearly_conserved_without_control_or_damping',
    'test/test_plant.py::test_jax_plant_matches_mujoco_c_over_5000_steps',
    'test/test_plant.py::test_mjx_backend_matches_mujoco_c',
    'test/test_plant.py::test_spring_force_is_minus_grad_of_potential',
    'test/test_session_reader.py::test_corrupt_metadata_is_a_problem_not_a_crash',
    'test/test_stiffness_scaled.py::test_closed_loop_jacobian_at_origin_is_hurwitz_for_random_weights',
    'test/test_stiffness_scaled.py::test_committed_scaled_controller_is_certified_and_reproduces_its_cost',
    'test/test_stiffness_scaled.py::test_output_is_the_stiffness_root_times_the_paper_output',
    'test/test_stiffness_scaled.py::test_plant_stiffness_bounds_the_chain_energy',
    'test/test_training.py::test_a_step_that_blows_up_is_undone_and_retried_at_half_the_length',
    'test/test_training.py::test_checkpoint_resume_reproduces_the_uninterrupted_run',
    'test/test_training.py::test_ninode_train_command_writes_a_certified_parameter_file',
    'test/test_training.py::test_population_members_train_independently',
    'test/test_training.py::test_training_lowers_the_cost_and_keeps_the_certificate',
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if ROS_FIXTURES & set(getattr(item, 'fixturenames', ())):
            item.add_marker(pytest.mark.ros)
        if item.nodeid.split('[')[0] in SLOW_TESTS:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope='module')
def controller_file(tmp_path_factory):
    """A certified, randomly initialised NINODE (seed 0) for the paper's chain, saved with that plant (a module that
    needs another controller defines its own controller_file)."""
    return generated_controller(tmp_path_factory.mktemp('controller'), 'ninode')


@pytest.fixture
def plant_params():
    return PLANT


@pytest.fixture
def ament_prefix(monkeypatch):
    """The venv as this process's AMENT_PREFIX_PATH, where the message schemas are installed (for sessions.schema and
    the session writer in this process); a module uses it with
    `pytestmark = pytest.mark.usefixtures('ament_prefix')`."""
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(VENV))


@pytest.fixture(scope='session')
def controller_files(tmp_path_factory):
    """Controller files for the paper's plant: ninode, linear_ni, lstm and the stiffness-scaled ninode (random
    initialisation, seed 0, certified, saved with the plant), each also as <kind>_params; made once per run for
    test_controller_node and test_node_hostile_controller."""
    folder = tmp_path_factory.mktemp('controllers')
    chain = load_chain(PLANT)
    out = {'plant': PLANT, 'chain': chain}
    for kind in ('ninode', 'linear_ni', 'lstm'):
        params = controllers.init_controller(kind, {'n': 3}, 0, plant_eta(chain))
        save_controller(folder / f'{kind}.yaml', params, plant=chain)
        out[kind] = folder / f'{kind}.yaml'
        out[kind + '_params'] = params
    scaled = controllers.init_controller('ninode', {'n': 3, 'design_stiffness': 'plant'}, 0, plant_eta(chain),
                                         plant_stiffness(chain))
    save_controller(folder / 'ninode_scaled.yaml', scaled, plant=chain)
    out['ninode_scaled'] = folder / 'ninode_scaled.yaml'
    return out


@pytest.fixture(scope='session')
def recorded(tmp_path_factory):
    """Two controllers (ninode seeds 0 and 1) and a 2 s lockstep and a 2 s realtime session of controller 0, recorded
    once per pytest run for test_replay and test_analysis (each session on a domain held while it runs)."""
    folder = tmp_path_factory.mktemp('recorded')
    paths = {'controllers': {seed: folder / f'ninode_seed{seed}.yaml' for seed in (0, 1)},
             'lockstep': folder / 'lockstep.mcap', 'realtime': folder / 'realtime.mcap', 'folder': folder}
    for seed, controller in paths['controllers'].items():
        assert cli.main(['init', '--plant', str(PLANT), '--out', str(controller), '--seed', str(seed),
                         '--paper-variant']) == 0
    record_session(folder, 'lockstep', paths['controllers'][0], 'lockstep', 2.0)
    record_session(folder, 'realtime', paths['controllers'][0], 'realtime', 2.0)
    return paths
