"""files.controller_setup.controller_setup: what the controller node decides before it touches ROS, called here with
plain values (no process, no ROS). Pins its guarantees: every parameter range check, where the plant constant comes
from (plant file > plant_eta > the recorded eta; a stiffness-scaled NINODE needs the plant file or a recorded
stiffness matrix and refuses plant_eta), the plant hash (warned, or refused with strict), the certificate (refused
with its numbers when it fails on the plant constant named) or an uncertified kind (refused unless
require_certificate is false), h (lockstep: the plant timestep), z, and the log lines in the node's order."""
import array
import dataclasses
import math
import re
import types
from pathlib import Path

import numpy as np
import pytest

from ninode_ros.cli import main
from ninode_ros.files import controller_file as files
from ninode_ros.files.controller_setup import (
    MAX_SESSION_ID_LENGTH,
    NO_CONTROLLER_FILE,
    ControllerSettings,
    ControllerSetup,
    ControllerSetupError,
    controller_setup,
)
from ninode_ros.model import controllers
from ninode_ros.model.certificate import certificate, describe
from ninode_ros.model.jax_config import configure_jax
from plant_sim.chain import load_chain, save_chain
from plant_sim.dynamics import plant_eta, plant_stiffness

configure_jax()      # float64, before any controller is built (what the node does first)
PLANT = Path(__file__).resolve().parents[1] / 'params' / 'plant_3mass.yaml'
CHAIN = load_chain(PLANT)
ETA = plant_eta(CHAIN)
SMALL = {'n': 3, 'widths': (8,), 'jr_hidden': (8,)}


def setup_of(controller, plant=None, **values) -> ControllerSetup:
    return controller_setup(ControllerSettings(controller_file=str(controller),
                                               plant_params_file='' if plant is None else str(plant), **values))


def refusal(controller, plant=None, **values) -> ControllerSetupError:
    with pytest.raises(ControllerSetupError) as info:
        setup_of(controller, plant, **values)
    return info.value


def save(path, params, plant=None):
    files.save_controller(path, params, plant=plant)
    return path


@pytest.fixture(scope='module')
def made(tmp_path_factory):
    """Controllers and plants besides conftest's controller_file (a certified NINODE saved with params/plant_3mass)."""
    d = tmp_path_factory.mktemp('setup')
    out = {}
    for kind, extra in (('lstm', []), ('scaled', ['--stiffness-scaled'])):
        out[kind] = d / f'{kind}.yaml'
        assert main(['init', '--plant', str(PLANT), '--out', str(out[kind])]
                    + (['--kind', kind] if kind == 'lstm' else extra)) == 0
    out['no_record'] = save(d / 'no_record.yaml', controllers.init_controller('ninode', SMALL, 1, ETA))
    out['scaled_no_record'] = save(d / 'scaled_no_record.yaml', controllers.init_controller(
        'ninode', {**SMALL, 'design_stiffness': 'plant'}, 2, ETA, plant_stiffness(CHAIN)))
    out['z2'] = save(d / 'z2.yaml', controllers.init_controller('ninode', {**SMALL, 'z_dim': 2}, 3, ETA), CHAIN)
    out['heavier'] = d / 'heavier_plant.yaml'     # the same springs (eta), other masses: another plant hash
    save_chain(dataclasses.replace(CHAIN, masses=tuple(2 * m for m in CHAIN.masses)), out['heavier'])
    out['weak'] = d / 'weak_plant.yaml'            # eta 10x smaller: no certificate holds on it
    save_chain(dataclasses.replace(CHAIN, k_linear=tuple(k / 10 for k in CHAIN.k_linear)), out['weak'])
    return out


def recorded_eta_edited(controller_file, tmp_path, eta: float):
    """The controller file with another recorded plant eta (not covered by the content hash)."""
    text = controller_file.read_text()
    new = re.sub(r'(\n      plant:\n        eta: )[0-9.e+-]+', rf'\g<1>{eta!r}', text, count=1)
    assert new != text
    path = tmp_path / 'edited.yaml'
    path.write_text(new)
    return path


# -- the parameter values ----------------------------------------------------------------------------------------
@pytest.mark.parametrize('values, message', [
    ({'mode': 'fast'}, "mode = 'fast': must be one of ['realtime', 'lockstep']"),
    ({'rate_hz': 0.0}, 'rate_hz = 0.0: must be in (0, 1e+06] (a tick period of at least 1 us)'),
    ({'rate_hz': -5.0}, 'rate_hz = -5.0: must be in (0, 1e+06] (a tick period of at least 1 us)'),
    ({'rate_hz': math.inf}, 'rate_hz = inf: must be in (0, 1e+06] (a tick period of at least 1 us)'),
    ({'rate_hz': math.nan}, 'rate_hz = nan: must be in (0, 1e+06] (a tick period of at least 1 us)'),
    # finite but absurd: 1 / 1e308 s is a period of 0 ns (the node divided by it)
    ({'rate_hz': 1e308}, 'rate_hz = 1e+308: must be in (0, 1e+06] (a tick period of at least 1 us)'),
    ({'measurement_timeout': 0.0}, 'measurement_timeout = 0.0: must be positive'),
    ({'measurement_timeout': math.nan}, 'measurement_timeout = nan: must be positive'),
    ({'qos_depth': 0}, 'qos_depth = 0: must be in [1, 100000]'),
    ({'qos_depth': 9_999_999_999}, 'qos_depth = 9999999999: must be in [1, 100000]'),   # rclpy raised a traceback
    ({'plant_eta': -1.0}, 'plant_eta = -1.0: must be positive (or 0 = unset)'),
    ({'plant_eta': math.inf}, 'plant_eta = inf: must be positive (or 0 = unset)'),
    ({'plant_eta': math.nan}, 'plant_eta = nan: must be positive (or 0 = unset)'),
    ({'max_abs_position': 0.0}, 'max_abs_position = 0.0: must be > 0 m (inf = no bound)'),
    ({'max_abs_position': math.nan}, 'max_abs_position = nan: must be > 0 m (inf = no bound)'),
    ({'session_id': 's' * (MAX_SESSION_ID_LENGTH + 1)}, 'session_id: 257 characters, at most 256'),
    # the order of the checks: the first parameter out of range is named
    ({'mode': 'fast', 'rate_hz': 0.0, 'qos_depth': 0}, "mode = 'fast': must be one of ['realtime', 'lockstep']"),
    ({'qos_depth': 0, 'plant_eta': -1.0}, 'qos_depth = 0: must be in [1, 100000]'),
])
def test_every_parameter_range_is_checked_before_any_file_is_read(tmp_path, values, message):
    missing = tmp_path / 'missing.yaml'
    assert str(refusal(missing, tmp_path / 'missing_plant.yaml', **values)) == message
    assert str(refusal('', **values)) == message      # before the missing controller file too


def test_the_edges_of_the_ranges_are_accepted(controller_file):
    setup = setup_of(controller_file, PLANT, max_abs_position=math.inf, session_id='s' * MAX_SESSION_ID_LENGTH,
                     qos_depth=1, measurement_timeout=1e-6, rate_hz=1e6)
    assert setup_of(controller_file, PLANT, qos_depth=100_000).settings.qos_depth == 100_000
    assert setup.h == 1e-6 and setup.settings.max_abs_position == math.inf


def test_settings_defaults_are_the_node_parameter_defaults():
    from ninode_ros.ros.controller_node import CONTROLLER_PARAMETERS  # rclpy is imported; nothing starts
    defaults = {spec.name: spec.default for spec in CONTROLLER_PARAMETERS}
    for field in dataclasses.fields(ControllerSettings):
        if field.name in ('controller_file', 'plant_params_file', 'controller_file_problem'):
            continue
        assert getattr(ControllerSettings(), field.name) == defaults[field.name], field.name


def test_no_controller_file_is_refused_with_the_reason_given(controller_file):
    assert str(refusal('')) == NO_CONTROLLER_FILE
    why = 'several --params-file arguments hold a controller ([a, b]); set controller_file to choose'
    assert str(refusal('', controller_file_problem=why)) == why


def test_unreadable_files_are_refused_naming_them(tmp_path, controller_file):
    missing_plant, missing = tmp_path / 'missing_plant.yaml', tmp_path / 'missing.yaml'
    assert str(refusal(controller_file, missing_plant)) == (f'plant_params_file: {missing_plant}: cannot read (No '
                                                            'such file or directory)')
    assert str(refusal(missing, PLANT)) == f'{missing}: cannot read (No such file or directory)'
    assert str(refusal(PLANT, PLANT)) == f"{PLANT}: no parameters for node /ninode_controller (entries: ['plant'])"


# -- the plant constant ------------------------------------------------------------------------------------------
def test_with_a_plant_file_everything_comes_from_it(controller_file):
    setup = setup_of(controller_file, PLANT)
    params, metadata = files.load_controller(controller_file, plant=CHAIN)
    assert setup.eta == ETA and setup.eta_source == f'plant_params_file {PLANT}' and setup.stiffness is None
    assert setup.chain == CHAIN and setup.plant_file == str(PLANT) and setup.controller_file == str(controller_file)
    assert setup.certificate == metadata['certificate'] and setup.certificate.holds
    assert setup.log == (('info', f'certificate holds: {describe(setup.certificate)} (plant_params_file {PLANT})'),)
    assert setup.infos == (setup.log[0][1],) and setup.warnings == ()
    assert setup.params.kind == 'ninode' and setup.certified_kind and not setup.stiffness_scaled
    assert setup.content_hash == metadata['content_hash'] == files.content_hash(params)
    assert setup.recorded_plant_hash == CHAIN.content_hash()
    assert setup.n == 3 and setup.joint_names == tuple(CHAIN.joint_names)
    assert setup.h == 1 / 500 and setup.z is None and setup.z_dim == 0
    declared = setup.config_parameters
    assert declared['controller.type'] == 'ninode' and declared['controller.content_hash'] == setup.content_hash
    assert declared['controller.format_version'] == files.FORMAT_VERSION
    assert declared['controller.plant.content_hash'] == CHAIN.content_hash()
    assert declared['controller.certificate.margin'] == pytest.approx(setup.certificate.margin)
    assert declared['controller.config.n'] == 3


def test_eta_source_plant_file_then_plant_eta_then_the_recorded_eta(controller_file, made, tmp_path):
    # the plant file wins over plant_eta (0.5 would fail the certificate)
    setup = setup_of(controller_file, PLANT, plant_eta=0.5)
    assert setup.eta == ETA and setup.eta_source == f'plant_params_file {PLANT}'
    assert setup.warnings[0] == (f'plant_eta = 0.5 ignored: the certificate is checked against plant_params_file '
                                 f'{PLANT} (eta = {ETA:.6g})')
    # no plant file: plant_eta, checked here, no warning
    setup = setup_of(controller_file, plant_eta=3.0)
    assert setup.eta == 3.0 and setup.eta_source == 'parameter plant_eta' and setup.certificate.eta == 3.0
    assert setup.warnings == () and setup.infos == (f'certificate holds: {describe(setup.certificate)} (parameter '
                                                    'plant_eta)',)
    assert setup.chain is None and setup.joint_names == ('mass_1', 'mass_2', 'mass_3')
    # neither: the eta recorded in the file, warned before the certificate line
    setup = setup_of(controller_file)
    assert setup.eta == ETA and setup.eta_source == f'controller.plant.eta recorded in {controller_file}'
    assert setup.log == (
        ('warn', f'no plant_params_file or plant_eta: checking the certificate against the recorded plant eta {ETA}'),
        ('info', f'certificate holds: {describe(setup.certificate)} ({setup.eta_source})'))
    # the recorded eta is what is checked: an edited one that fails is refused (the warning comes with the refusal)
    edited = recorded_eta_edited(controller_file, tmp_path, 0.5)
    error = refusal(edited)
    assert str(error).startswith(f'{edited}: certificate against eta = 0.5 (controller.plant.eta recorded in '
                                 f'{edited}) fails: certificate violated: mu_hi >= sqrt(eta) gamma')
    assert error.log == (('warn', 'no plant_params_file or plant_eta: checking the certificate against the recorded '
                                  'plant eta 0.5'),)
    # none of the three
    assert str(refusal(made['no_record'])) == ('no plant eta to check the certificate against: set plant_params_file '
                                               'or plant_eta')
    assert setup_of(made['no_record'], plant_eta=ETA).eta == ETA


def test_stiffness_scaled_needs_the_plant_file_or_a_recorded_stiffness(made):
    scaled = made['scaled']
    setup = setup_of(scaled, PLANT)
    assert setup.stiffness_scaled and setup.certificate.constant == 'eta_S' and setup.certificate.holds
    assert setup.eta_source == f'plant_params_file {PLANT}' and setup.stiffness is None and setup.warnings == ()
    # no plant file: the recorded stiffness matrix, warned
    setup = setup_of(scaled)
    np.testing.assert_array_equal(setup.stiffness, plant_stiffness(CHAIN))
    assert setup.eta == pytest.approx(ETA) and setup.certificate.constant == 'eta_S'
    assert setup.eta_source == f'controller.plant.stiffness recorded in {scaled}'
    assert setup.log == (
        ('warn', 'no plant_params_file: checking the certificate against the recorded plant stiffness matrix'),
        ('info', f'certificate holds: {describe(setup.certificate)} ({setup.eta_source})'))
    # plant_eta is refused, even with a recorded stiffness
    assert str(refusal(scaled, plant_eta=2.5)) == (
        f"{scaled}: a stiffness-scaled NINODE is certified against the plant's stiffness matrix, not plant_eta: set "
        'plant_params_file')
    # nothing recorded
    assert str(refusal(made['scaled_no_record'])) == (
        f"{made['scaled_no_record']}: a stiffness-scaled NINODE needs the plant's stiffness matrix: set "
        'plant_params_file (the file records none)')
    # a plant file whose stiffness fails the certificate
    assert 'certificate violated: mu_hi >= sqrt(eta_S) gamma' in str(refusal(scaled, made['weak']))


# -- the plant hash ----------------------------------------------------------------------------------------------
def test_a_plant_hash_mismatch_warns_and_strict_refuses(controller_file, made):
    heavier = load_chain(made['heavier'])
    assert plant_eta(heavier) == ETA and heavier.content_hash() != CHAIN.content_hash()
    message = (f"plant {made['heavier']} (hash {heavier.content_hash()[:12]}) is not the plant the controller was "
               f'made for (hash {CHAIN.content_hash()[:12]})')
    setup = setup_of(controller_file, made['heavier'])
    assert setup.log == (('warn', message),
                         ('info', f"certificate holds: {describe(setup.certificate)} (plant_params_file "
                                  f"{made['heavier']})"))
    assert setup.recorded_plant_hash == CHAIN.content_hash() and setup.chain == heavier
    error = refusal(controller_file, made['heavier'], strict=True)
    assert str(error) == message + ' and strict is set' and error.log == ()
    assert setup_of(controller_file, PLANT, strict=True).warnings == ()


def test_strict_needs_a_plant_file_and_a_recorded_hash(controller_file, made):
    assert str(refusal(controller_file, strict=True)) == 'strict needs plant_params_file (to compare the plant hash)'
    assert str(refusal(controller_file, strict=True, plant_eta=ETA)) == ('strict needs plant_params_file (to compare '
                                                                         'the plant hash)')
    assert str(refusal(made['no_record'], PLANT, strict=True)) == (f"strict: {made['no_record']} records no plant "
                                                                   'hash to compare with')
    assert setup_of(made['no_record'], PLANT).warnings == ()     # no recorded hash, no strict: nothing to compare


# -- the certificate ---------------------------------------------------------------------------------------------
def test_a_certificate_that_fails_on_the_given_eta_is_refused_with_its_numbers(controller_file, made):
    params, _ = files.load_controller(controller_file)
    failed = certificate(params, 0.5)
    assert not failed.holds
    assert str(refusal(controller_file, plant_eta=0.5)) == (
        f'{controller_file}: certificate against eta = 0.5 (parameter plant_eta) fails: certificate violated: '
        f'mu_hi >= sqrt(eta) gamma; {describe(failed)}')
    # against a plant file: load_controller's refusal, naming the plant
    weak = load_chain(made['weak'])
    error = str(refusal(controller_file, made['weak']))
    assert error.startswith(f'{controller_file}: certificate against the plant (hash {weak.content_hash()[:12]}) '
                            'fails: certificate violated') and f'eta = {plant_eta(weak):.6g}' in error


def test_an_uncertified_kind_is_refused_unless_require_certificate_is_false(made):
    lstm = made['lstm']
    assert str(refusal(lstm, PLANT)) == (f'{lstm}: a lstm controller has no stability certificate; set '
                                         'require_certificate:=false to run it anyway')
    setup = setup_of(lstm, PLANT, require_certificate=False)
    assert setup.params.kind == 'lstm' and setup.certificate is None and not setup.certified_kind
    assert setup.log == (('warn', 'lstm controller: NO stability certificate (require_certificate is false)'),)
    assert 'controller.certificate.margin' not in setup.config_parameters


# -- h and z -----------------------------------------------------------------------------------------------------
def test_lockstep_h_is_the_plant_timestep(controller_file):
    assert CHAIN.timestep == 0.002
    setup = setup_of(controller_file, PLANT, mode='lockstep', rate_hz=250.0)
    assert setup.h == CHAIN.timestep
    assert setup.log[-1] == ('warn', 'lockstep: rate_hz = 250.0 ignored, h = the plant timestep 0.002 s')
    assert setup.log[0][0] == 'info'          # after the certificate line, as the node logged them
    assert setup_of(controller_file, PLANT, mode='lockstep').warnings == ()     # 1 / 500 Hz is the timestep
    assert setup_of(controller_file, mode='lockstep', rate_hz=250.0, plant_eta=ETA).h == 1 / 250   # no plant file
    assert setup_of(controller_file, PLANT, rate_hz=250.0).h == 1 / 250                            # realtime


def test_z_defaults_to_zeros_and_must_be_z_dim_finite_numbers(controller_file, made):
    z2 = made['z2']
    setup = setup_of(z2, PLANT)
    assert setup.z_dim == 2 and setup.z.tolist() == [0.0, 0.0]
    assert setup_of(z2, PLANT, z=[0.5, -1.0]).z.tolist() == [0.5, -1.0]
    assert setup_of(z2, PLANT, z=array.array('d', [0.5, -1.0])).z.tolist() == [0.5, -1.0]   # as rclpy gives it
    assert setup_of(z2, PLANT, z=[1, 2]).z.dtype == float
    for z, shown in (([1.0], '[1.0]'), ([1.0, math.nan], '[1.0, nan]'), ([1.0, 2.0, 3.0], '[1.0, 2.0, 3.0]'),
                     ([1.0, math.inf], '[1.0, inf]'), (array.array('d', [1.0]), '[1.0]'), (1.0, '1.0'),
                     (['a', 'b'], "['a', 'b']"), ('ab', "'ab'")):
        assert str(refusal(z2, PLANT, z=z)) == f'z = {shown}: the controller needs 2 finite extra inputs', z
    assert str(refusal(controller_file, PLANT, z=[1.0])) == 'z = [1.0]: the controller needs 0 finite extra inputs'


def test_the_setup_error_is_a_value_error_of_one_line(controller_file):
    error = refusal(controller_file, plant_eta=0.5)
    assert isinstance(error, ValueError) and '\n' not in str(error)


def test_the_node_logs_the_lines_in_order_at_their_levels(capfd):
    """ControllerNode._log_lines on a bare rclpy logger (no rclpy.init, no node): both levels in one list (rclpy
    refuses one call site logging at two severities)."""
    import rclpy.logging  # only these two tests import ROS modules

    from ninode_ros.ros.controller_node import ControllerNode
    fake_node = types.SimpleNamespace(get_logger=lambda: rclpy.logging.get_logger('controller_setup_test'))
    ControllerNode._log_lines(fake_node, (('warn', 'first'), ('info', 'second'), ('warn', 'third')))
    captured = capfd.readouterr()
    printed = captured.err + captured.out
    lines = [line for line in printed.splitlines() if 'controller_setup_test' in line]
    assert [line.split(']')[0] for line in lines] == ['[WARN', '[INFO', '[WARN'], printed
    assert [line.rsplit(': ', 1)[1] for line in lines] == ['first', 'second', 'third']
