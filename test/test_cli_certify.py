"""`ninode init` and `ninode certify`: exit status and printed numbers."""
import dataclasses
import subprocess
import sys

import pytest

from ninode_ros.cli import main
from plant_sim.chain import load_chain, save_chain
from plant_sim.dynamics import plant_eta


@pytest.fixture
def soft_plant(tmp_path, plant_params):
    """The paper chain with the first spring 3x softer: eta = 1.30, below rho^2 * 2.58."""
    path = tmp_path / 'soft.yaml'
    save_chain(dataclasses.replace(load_chain(plant_params), k_linear=(5.0, 10.0, 20.0)), path)
    return path


def test_init_then_certify_holds(tmp_path, plant_params, capsys):
    out = tmp_path / 'c.yaml'
    assert main(['init', '--plant', str(plant_params), '--out', str(out), '--seed', '3', '--m', '8',
                 '--paper-variant']) == 0
    assert 'margin = 0.100000' in capsys.readouterr().out
    assert main(['certify', str(out), '--plant', str(plant_params)]) == 0
    printed = capsys.readouterr().out
    eta = plant_eta(load_chain(plant_params))
    assert f'eta    = {eta:.6f}' in printed and 'gamma  = 1.000000' in printed
    assert f'mu_hi  = {0.9 * eta ** 0.5:.6f}' in printed and 'margin = 0.100000' in printed
    assert 'certificate holds' in printed and 'the plant the controller was saved with' in printed


@pytest.mark.parametrize('kind', ['linear_ni', 'ppf'])
def test_init_baselines_certify(tmp_path, plant_params, kind, capsys):
    out = tmp_path / f'{kind}.yaml'
    assert main(['init', '--plant', str(plant_params), '--out', str(out), '--kind', kind]) == 0
    assert main(['certify', str(out), '--plant', str(plant_params)]) == 0
    assert 'certificate holds' in capsys.readouterr().out


def test_certify_against_a_softer_plant_fails(tmp_path, plant_params, soft_plant, capsys):
    out = tmp_path / 'c.yaml'
    assert main(['init', '--plant', str(plant_params), '--out', str(out), '--paper-variant']) == 0
    assert main(['certify', str(out), '--plant', str(soft_plant)]) == 1
    captured = capsys.readouterr()
    assert 'eta    = 1.303868' in captured.out and 'certificate fails' in captured.out
    assert 'mu_hi >= sqrt(eta) gamma' in captured.err and 'not the plant the controller was saved with' in captured.out


def test_certify_lstm_has_no_certificate(tmp_path, plant_params, capsys):
    out = tmp_path / 'lstm.yaml'
    assert main(['init', '--plant', str(plant_params), '--out', str(out), '--kind', 'lstm']) == 0
    assert main(['certify', str(out), '--plant', str(plant_params)]) == 1
    assert 'no stability guarantee' in capsys.readouterr().out


def test_malformed_files_exit_2(tmp_path, plant_params, capsys):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('ninode_controller:\n  ros__parameters:\n    controller: {kind: ninode}\n')
    assert main(['certify', str(bad), '--plant', str(plant_params)]) == 2
    assert 'controller.format_version is missing' in capsys.readouterr().err
    assert main(['certify', str(plant_params), '--plant', str(plant_params)]) == 2
    assert main(['init', '--plant', str(bad), '--out', str(tmp_path / 'x.yaml')]) == 2
    assert main(['init', '--plant', str(plant_params), '--out', str(tmp_path / 'x.yaml'), '--kind', 'ppf',
                 '--m', '4']) == 2
    assert '--m does not apply to ppf' in capsys.readouterr().err


def test_certify_as_a_subprocess(tmp_path, plant_params, soft_plant):
    out = tmp_path / 'c.yaml'
    assert main(['init', '--plant', str(plant_params), '--out', str(out), '--paper-variant']) == 0
    command = [sys.executable, '-m', 'ninode_ros.cli', 'certify', str(out), '--plant']
    ok = subprocess.run(command + [str(plant_params)], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and 'margin = ' in ok.stdout, ok.stderr
    fails = subprocess.run(command + [str(soft_plant)], capture_output=True, text=True, timeout=120)
    assert fails.returncode == 1 and 'certificate FAILS' in fails.stderr
