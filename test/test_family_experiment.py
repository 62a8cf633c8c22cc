"""`ninode experiment family`: the nominal-trained and family-trained NINODE and the baselines, trained as one sweep
and measured on the same held-out members. Its member values are those of `ninode robustness` on the same files;
the family-trained controller is certified for every member; a rerun keeps every trial; flags that do not belong
to the experiment are refused with one line."""
import json
import subprocess
import sys

import numpy as np
import pytest

from ninode_ros.files.controller_file import load_controller
from plant_sim.family import load_family, weakest_member

from support import PARAMS, REPO, run_cli

FAMILY = PARAMS / 'family_3mass.yaml'
SHORT = ('--steps', 3, '--horizon', 500, '--samples', 20, '--family-batch', 2, '--kinds', 'ninode', 'linear_ni')
TIMEOUT = 900


def experiment(out, *extra):
    return subprocess.run([sys.executable, '-m', 'ninode_ros.cli', 'experiment', 'family', '--family', str(FAMILY),
                           '--out', str(out), *map(str, SHORT), *map(str, extra)], cwd=REPO, capture_output=True,
                          text=True, timeout=TIMEOUT)


@pytest.mark.slow
def test_the_family_experiment_compares_on_held_out_members_and_a_rerun_keeps_it(tmp_path):
    out = tmp_path / 'family'
    result = experiment(out, '--workers', 2, '--stiffness-scaled', '--family-nominal-weight', 0.5)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((out / 'report.json').read_text())
    assert report['plan']['nominal_weight'] == 0.5 and 'nominal plant weight 0.5' in (out / 'report.md').read_text()
    labels = list(report['controllers'])
    assert labels == ['ninode (nominal-trained, seed 0)', 'linear_ni (nominal-trained, seed 0)',
                      'ninode (family-trained, seed 0)']
    assert report['samples'] == 20 and report['plan']['variant'] == 'stiffness_scaled'

    # the family-trained file is certified for every member (its softest), and `ninode certify --family` agrees
    family = load_family(FAMILY)
    family_file = out / report['controllers']['ninode (family-trained, seed 0)']['params_file']
    _, metadata = load_controller(family_file, plant=weakest_member(family))
    assert metadata['extra']['family_nominal_weight'] == 0.5
    certify = run_cli('certify', family_file, '--family', FAMILY)
    assert certify.returncode == 0, certify.stdout + certify.stderr

    # every member's value is what `ninode robustness` computes for the same files on the same members
    files = [out / report['controllers'][label]['params_file'] for label in labels]
    robustness = run_cli('robustness', *[a for f in files for a in ('--controller', f)], '--family', FAMILY,
                         '--samples', 20, '--out', tmp_path / 'robustness', timeout=TIMEOUT)
    assert robustness.returncode == 0, robustness.stdout + robustness.stderr
    alone = json.loads((tmp_path / 'robustness' / 'report.json').read_text())['controllers']
    for label, path in zip(labels, files):
        for key in ('J', 'q_ratio', 'rate', 'certified'):
            np.testing.assert_array_equal(report['controllers'][label]['members'][key],
                                          alone[str(path)]['members'][key], err_msg=f'{label} {key}')

    # the comparison and the targets are the report's own numbers
    comparison, = report['comparison']
    family_j = np.array(report['controllers']['ninode (family-trained, seed 0)']['members']['J'])
    nominal_j = np.array(report['controllers']['ninode (nominal-trained, seed 0)']['members']['J'])
    assert comparison['J_p95'] == pytest.approx([np.percentile(family_j, 95), np.percentile(nominal_j, 95),
                                                 np.percentile(family_j, 95) / np.percentile(nominal_j, 95)])
    p95 = next(t for t in report['targets'] if t['target'].startswith('95th-percentile J'))
    assert p95['value'] == pytest.approx(comparison['J_p95'][2]) and p95['met'] == (p95['value'] <= 0.8)
    markdown = (out / 'report.md').read_text()
    assert '## Targets' in markdown and ('met' in markdown) and (out / 'robustness.png').stat().st_size > 10_000

    again = experiment(out, '--workers', 2, '--stiffness-scaled', '--family-nominal-weight', 0.5)
    assert again.returncode == 0, again.stdout + again.stderr
    assert '3 trials: 3 finished earlier (kept), 0 to run' in again.stdout
    assert json.loads((out / 'report.json').read_text()) == report


@pytest.mark.parametrize('name, flags, message', [
    ('family', ('--family', FAMILY, '--r', 1.0), '--r is not an option of `family`'),
    ('family', ('--family', FAMILY, '--plant', PARAMS / 'plant_3mass.yaml'), '--plant is not an option of `family`'),
    ('paper', ('--samples', 10), '--samples is not an option of `paper` (it is for `family`)'),
    ('family', (), '`family` needs --family FILE'),
    ('family', ('--family', FAMILY, '--samples', 0), '--samples 0: expected 1 to'),
    ('family', ('--family', FAMILY, '--family-batch', 10 ** 9), '--family-batch 1000000000: expected 1 to'),
    ('family', ('--family', FAMILY, '--seeds', 1, 1), '--seeds 1 1: a value is listed twice'),
    ('paper', ('--r', 1, 1), '--r 1.0 1.0: a value is listed twice'),       # one row and one file per r
    ('plant', ('--plant', PARAMS / 'plant_3mass.yaml', '--kinds', 'lstm', 'lstm'), '--kinds lstm lstm: a value is'),
    ('family', ('--family', FAMILY, '--family-nominal-weight', 2), '--family-nominal-weight 2.0: expected 0 to 1'),
    ('paper', ('--family-nominal-weight', 0.5), '--family-nominal-weight is not an option of `paper`'),
    ('family', ('--family', FAMILY, '--kinds', 'lstm'), 'the kinds include ninode'),
    ('family', ('--family', PARAMS / 'plant_3mass.yaml'), 'plant_3mass.yaml'),
])
def test_bad_family_experiment_input_exits_2_with_one_line(tmp_path, name, flags, message):
    result = run_cli('experiment', name, '--out', tmp_path / 'out', *flags)
    assert result.returncode == 2, result.stdout + result.stderr
    assert message in result.stderr and result.stderr.count('\n') == 1, result.stderr
    assert not (tmp_path / 'out' / 'report.json').exists()


@pytest.mark.parametrize('name', ['family', 'paper'])
def test_an_out_that_is_a_file_exits_2_with_one_line_and_keeps_the_file(tmp_path, name):
    out = tmp_path / 'results.txt'
    out.write_text('kept')
    result = run_cli('experiment', name, '--out', out, *(('--family', FAMILY) if name == 'family' else ()))
    assert result.returncode == 2 and 'exists and is not a folder' in result.stderr, result.stdout + result.stderr
    assert result.stderr.count('\n') == 1 and out.read_text() == 'kept'
