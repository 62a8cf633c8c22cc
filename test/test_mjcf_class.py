"""The MJCF class (plant_sim.mjcf_class): hostile files, every kind of out-of-class model, the committed examples."""
import math
import os

import mujoco
import numpy as np
import pytest

from plant_sim.mjcf_chain import CHAIN_3MASS, linear_chain_mjcf, repeated_chain
from plant_sim.mjcf_class import (
    MAX_MJCF_BYTES,
    MjcfClassError,
    c_number,
    check_class,
    check_expanded_size,
    load_model,
)

from support import REPO

PARAMS = REPO / 'params'
EXAMPLES = ['arm_3link', 'beam_10link', 'chain_3mass_linear', 'chain_100mass_linear']

# One hinge pendulum hanging at its spring reference, one motor: in the class. The cases below change one thing.
OPTION = '<option timestep="0.002" integrator="Euler"><flag contact="disable"/></option>'
BODY = ('<body name="link"><joint name="swing" type="hinge" axis="0 1 0" stiffness="10"/>'
        '<inertial pos="0 0 -0.2" mass="1" diaginertia="0.01 0.01 0.01"/>'
        '<geom name="rod" type="capsule" fromto="0 0 0 0 0 -0.4" size="0.02" mass="0"/></body>')
MOTOR = '<actuator><motor name="drive" joint="swing"/></actuator>'


def mjcf(option=OPTION, body=BODY, actuator=MOTOR, extra='') -> str:
    return f'<mujoco>{option}<worldbody>{body}</worldbody>{extra}{actuator}</mujoco>'


def write(tmp_path, text, name='model.xml'):
    path = tmp_path / name
    path.write_text(text) if isinstance(text, str) else path.write_bytes(text)
    return path


SLIDER = '<body name="cart"><joint name="slide" type="slide" axis="1 0 0" stiffness="5"/><inertial pos="0 0 0" ' \
         'mass="1" diaginertia="0.01 0.01 0.01"/></body>'
TWO = mjcf(body=BODY + SLIDER, actuator='<actuator><motor joint="swing"/><motor joint="slide"/></actuator>')

OUT_OF_CLASS = {
    'free joint': (mjcf(body=BODY.replace('type="hinge" axis="0 1 0"', 'type="free"'), actuator=''),
                   r"joint 0 \('swing'\) is a mjJNT_FREE joint: only hinge and slide"),
    'ball joint': (mjcf(body=BODY.replace('type="hinge" axis="0 1 0"', 'type="ball"'), actuator=''),
                   r"joint 0 \('swing'\) is a mjJNT_BALL joint"),
    'two joints on a body': (mjcf(body=BODY.replace('<inertial', '<joint name="twist" axis="1 0 0"/><inertial'),
                                  actuator='<actuator><motor joint="swing"/><motor joint="twist"/></actuator>'),
                             r"body 1 \('link'\) has 2 joints: .*split it into a chain of child bodies"),
    'no actuator': (mjcf(actuator=''), r'0 actuators for 1 joints: exactly one motor per joint'),
    'two actuators on a joint': (mjcf(body=BODY + SLIDER,
                                      actuator='<actuator><motor joint="swing"/><motor joint="swing"/></actuator>'),
                                 r"joint 0 \('swing'\) has two actuators"),
    'actuator on a tendon': (mjcf(extra='<tendon><fixed name="t"><joint joint="swing" coef="1"/></fixed></tendon>',
                                  actuator='<actuator><motor tendon="t"/></actuator>'),
                             r'actuator 0 acts through mjTRN_TENDON: only motors on a joint'),
    'actuator on a site': (mjcf(body=BODY.replace('<geom', '<site name="tip"/><geom'),
                                actuator='<actuator><motor site="tip"/></actuator>'),
                           r'acts through mjTRN_SITE'),
    'gear not 1': (mjcf(actuator='<actuator><motor name="drive" joint="swing" gear="2"/></actuator>'),
                   r"actuator 0 \('drive'\) has gear \[2\.0, 0\.0.*must be \[1, 0, 0, 0, 0, 0\]"),
    'position servo': (mjcf(actuator='<actuator><position name="drive" joint="swing" kp="5"/></actuator>'),
                       r"actuator 0 \('drive'\) (is not a plain motor|has a bias force)"),
    'gain not 1': (mjcf(actuator='<actuator><general name="drive" joint="swing" gainprm="3"/></actuator>'),
                   r"is not a plain motor \(gain type mjGAIN_FIXED, gain 3\.0\)"),
    'activation dynamics': (mjcf(actuator='<actuator><general joint="swing" dyntype="filter" dynprm="0.1"/>'
                                          '</actuator>'), r'has activation dynamics \(mjDYN_FILTER\)'),
    'ctrl limits': (mjcf(actuator='<actuator><motor joint="swing" ctrllimited="true" ctrlrange="-1 1"/></actuator>'),
                    r'has ctrllimited: control limits are refused'),
    'force limits': (mjcf(actuator='<actuator><motor joint="swing" forcelimited="true" forcerange="-1 1"/>'
                                   '</actuator>'), r'has forcelimited: force limits are refused'),
    'joint limits': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="10" limited="true" range="-1 1"')),
                     r"joint 0 \('swing'\) has a range \(limited\): joint limits are refused"),
    'contacts on': (mjcf(option='<option integrator="Euler"/>', body=BODY.replace('mass="0"', 'mass="0"') +
                         '<geom name="floor" type="plane" pos="0 0 -1" size="1 1 0.1"/>'),
                    r'geoms \d and \d can collide \(contype/conaffinity bit 0\): disable contacts'),
    'contact pair': (mjcf(option='<option integrator="Euler"/>',
                          body=BODY.replace('<geom ', '<geom contype="0" conaffinity="0" ')
                          + '<geom name="floor" type="plane" pos="0 0 -1" size="1 1 0.1" contype="0" conaffinity="0"/>',
                          extra='<contact><pair geom1="rod" geom2="floor"/></contact>'),
                     r'1 explicit contact pairs: disable contacts'),
    'equality': (mjcf(body=BODY + SLIDER, extra='<equality><joint joint1="swing" joint2="slide"/></equality>',
                      actuator='<actuator><motor joint="swing"/><motor joint="slide"/></actuator>'),
                 r'1 equality constraints: constraints are refused'),
    'frictionloss': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="10" frictionloss="0.1"')),
                     r"joint 0 \('swing'\) has frictionloss 0\.1: friction is refused"),
    'spatial tendon': (mjcf(body=BODY.replace('<geom', '<site name="tip"/><geom') + '<site name="post" pos="1 0 0"/>',
                            extra='<tendon><spatial name="cable"><site site="post"/><site site="tip"/></spatial>'
                                  '</tendon>'),
                       r"tendon 0 \('cable'\) is a spatial tendon: only fixed tendons"),
    'tendon limits': (mjcf(extra='<tendon><fixed name="t" limited="true" range="-1 1"><joint joint="swing" coef="1"/>'
                                 '</fixed></tendon>'), r"tendon 0 \('t'\) has a range \(limited\)"),
    'tendon deadband': (TWO.replace('</worldbody>', '</worldbody><tendon><fixed name="coupling" stiffness="3" '
                                    'springlength="-0.1 0.1"><joint joint="swing" coef="1"/><joint joint="slide" '
                                    'coef="-1"/></fixed></tendon>'),
                        r"tendon 0 \('coupling'\) has spring length \[-0\.1, 0\.1\] but its length at the spring "
                        r'reference \(q = 0\) is 0\.0: set springlength to it \(no deadband\)'),
    'tendon rest length off': (TWO.replace('</worldbody>', '</worldbody><tendon><fixed name="coupling" stiffness="3" '
                                           'springlength="0.5 0.5"><joint joint="swing" coef="1"/></fixed></tendon>'),
                               r"tendon 0 \('coupling'\) has spring length \[0\.5, 0\.5\]"),
    'negative stiffness': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="-10"')),
                           r"joint 0 \('swing'\) has stiffness -10\.0: must be >= 0"),
    'nonlinear stiffness': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="10 2 3"')),
                            r"joint 0 \('swing'\) has nonlinear stiffness \(stiffnesspoly \[2\.0, 3\.0\]\)"),
    'nonlinear damping': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="10" damping="1 2 3"')),
                          r"joint 0 \('swing'\) has nonlinear damping"),
    'plastic spring': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="10" springyield="1"')),
                       r"joint 0 \('swing'\) has a plastic spring \(springyield\)"),
    'negative damping': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="10" damping="-1"')),
                         r"joint 0 \('swing'\) has damping -1\.0: must be >= 0"),
    'negative tendon stiffness': (mjcf(extra='<tendon><fixed name="t" stiffness="-1"><joint joint="swing" coef="1"/>'
                                             '</fixed></tendon>'), r"tendon 0 \('t'\) has stiffness -1\.0"),
    'implicit integrator': (mjcf(option=OPTION.replace('Euler', 'implicit')),
                            r'integrator mjINT_IMPLICIT is refused: only Euler and RK4'),
    'implicitfast integrator': (mjcf(option=OPTION.replace('Euler', 'implicitfast')),
                                r'integrator mjINT_IMPLICITFAST is refused'),
    'mocap body': (mjcf(body=BODY + '<body name="target" mocap="true"/>'), r'1 mocap bodies'),
    'fluid density': (mjcf(option=OPTION.replace('integrator', 'density="1.2" integrator')),
                      r'fluid forces are refused: density 1\.2'),
    'fluid viscosity': (mjcf(option=OPTION.replace('integrator', 'viscosity="0.1" integrator')),
                        r'fluid forces are refused: .*viscosity 0\.1'),
    'wind': (mjcf(option=OPTION.replace('integrator', 'wind="1 0 0" integrator')), r'fluid forces .*wind \[1\.0'),
    'gravity compensation': (mjcf(body=BODY.replace('<body name="link">', '<body name="link" gravcomp="1">')),
                             r"body 1 \('link'\) has gravcomp 1\.0: gravity compensation is refused"),
    'springs disabled': (mjcf(option=OPTION.replace('<flag contact="disable"/>',
                                                    '<flag contact="disable" spring="disable"/>')),
                         r'springs are disabled \(mjDSBL_SPRING\)'),
    'not an equilibrium': (mjcf(body=BODY.replace('pos="0 0 -0.2"', 'pos="0.1 0 -0.2"')),
                           r'q = 0 is not an equilibrium: net force \[.*\] at the spring reference; set springref '
                           r'so gravity is balanced or turn the model'),
    'springref off the hanging pose': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="10" springref="30"')),
                                       r'q = 0 is not an equilibrium'),
    # finite but absurd values (the chain's ranges, plant_sim.chain.VALUE_RANGES)
    'tiny timestep': (mjcf(option=OPTION.replace('0.002', '1e-300')), r'timestep 1e-300 is outside \[1e-06, 0\.1\] s'),
    'huge gravity': (mjcf(option=OPTION.replace('integrator', 'gravity="0 0 -1e300" integrator')),
                     r'gravity \[0\.0, 0\.0, -1e\+300\]: a component above 1000 m/s\^2'),
    'huge mass': (mjcf(body=BODY.replace('mass="1"', 'mass="1e300"')),
                  r"body 1 \('link'\) has mass 1e\+300: outside \[0, 1e\+09\]"),
    'huge inertia': (mjcf(body=BODY.replace('diaginertia="0.01 0.01 0.01"', 'diaginertia="1e200 1e200 1e200"')),
                     r"body 1 \('link'\) has inertia 1e\+200"),
    'far centre of mass': (mjcf(body=BODY.replace('pos="0 0 -0.2"', 'pos="0 0 -1e200"')),
                           r"body 1 \('link'\) has centre of mass -1e\+200: outside"),
    'far body': (mjcf(body=BODY.replace('<body name="link">', '<body name="link" pos="1e300 0 0">')),
                 r"body 1 \('link'\) has pos 1e\+300"),
    'huge stiffness': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="1e300"')),
                       r"joint 0 \('swing'\) has stiffness 1e\+300: outside \[0, 1e\+12\]"),
    'huge damping': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="10" damping="1e300"')),
                     r"joint 0 \('swing'\) has damping 1e\+300"),
    'huge armature': (mjcf(body=BODY.replace('stiffness="10"', 'stiffness="10" armature="1e300"')),
                      r"joint 0 \('swing'\) has armature 1e\+300"),
    'far springref': (mjcf(option=OPTION.replace('contact="disable"', 'contact="disable" gravity="disable"'),
                           body=SLIDER.replace('stiffness="5"', 'stiffness="5" springref="1e300"'),
                           actuator='<actuator><motor joint="slide"/></actuator>'),
                      r"joint 0 \('slide'\) has springref 1e\+300"),
    'huge tendon stiffness': (mjcf(extra='<tendon><fixed name="t" stiffness="1e300"><joint joint="swing" coef="1"/>'
                                         '</fixed></tendon>'), r"tendon 0 \('t'\) has stiffness 1e\+300"),
}


@pytest.mark.parametrize('case', sorted(OUT_OF_CLASS))
def test_out_of_class_model_is_refused_with_the_reason(tmp_path, case):
    text, reason = OUT_OF_CLASS[case]
    with pytest.raises(MjcfClassError, match=reason) as refused:
        load_model(write(tmp_path, text))
    assert '\n' not in str(refused.value)


def test_the_base_model_is_in_the_class(tmp_path):
    load_model(write(tmp_path, mjcf()))
    load_model(write(tmp_path, mjcf(option=OPTION.replace('Euler', 'RK4'))))
    # contacts off by geom bits instead of the flag; gravity disabled by the flag (then any springref is at rest)
    load_model(write(tmp_path, mjcf(option='<option/>', body=BODY.replace('<geom ', '<geom contype="0" '
                                                                                    'conaffinity="0" '))))
    off = BODY.replace('stiffness="10"', 'stiffness="10" springref="30"')
    load_model(write(tmp_path, mjcf(option=OPTION.replace('contact="disable"', 'contact="disable" gravity="disable"'),
                                    body=off)))


def test_too_many_joints_is_refused(tmp_path):
    text = linear_chain_mjcf([1.0] * 1001, [1.0] * 1001, name='too_long')
    assert len(text.encode()) <= MAX_MJCF_BYTES
    with pytest.raises(MjcfClassError, match='more than 1000 joints'):
        load_model(write(tmp_path, text))


def test_malformed_xml_is_refused_on_one_clipped_line(tmp_path):
    with pytest.raises(MjcfClassError, match=r"not well-formed XML") as refused:
        load_model(write(tmp_path, '<mujoco><worldbody><body>\n' + 'x' * 1000))
    message = str(refused.value)
    assert '\n' not in message and len(message) < 200 + 150 + len(str(tmp_path))


NESTED_REPLICATE = ('<mujoco><option><flag contact="disable"/></option><worldbody>' + '<replicate count="200">' * 3
                    + '<body><joint type="slide" axis="1 0 0" stiffness="1"/><inertial pos="0 0 0" mass="1" '
                    'diaginertia="1 1 1"/></body>' + '</replicate>' * 3 + '</worldbody></mujoco>')


@pytest.mark.parametrize('text, reason', [
    (NESTED_REPLICATE, 'more than 2000 bodies'),                                # 8 million bodies, 300 bytes
    (NESTED_REPLICATE.replace('<body>', '<body><body/>').replace('</body>', '</body>'), 'more than 2000 bodies'),
    (NESTED_REPLICATE.replace('count="200"', 'count="11"'), 'more than 1000 joints'),     # 1331 joints
    ('<!DOCTYPE m [<!ENTITY e "x">]>' + mjcf(), 'DOCTYPE or <!ENTITY'),
    (mjcf(extra='<worldbody><composite type="particle" count="2 2 2"/></worldbody>'), '<composite'),
    (mjcf(extra='<worldbody><flexcomp name="f" type="grid" count="3 3 1"/></worldbody>'), '<flexcomp'),
])
def test_a_model_too_big_once_expanded_is_refused_before_mujoco_compiles_it(tmp_path, text, reason):
    """A few hundred bytes of nested <replicate> asked MuJoCo for 8 million bodies (minutes, gigabytes): the bodies,
    joints and elements are counted from the XML first, every replicate expanded."""
    with pytest.raises(MjcfClassError, match=reason) as refused:
        load_model(write(tmp_path, text))
    assert '\n' not in str(refused.value)


@pytest.mark.parametrize('old, new, word', [
    ('stiffness="10"', 'stiffness="nan"', 'nan'),
    ('mass="1"', 'mass="inf"', 'inf'),
    ('mass="1"', 'mass="1e400"', '1e400'),                      # finite text, infinite double
    ('pos="0 0 -0.2"', 'pos="0 -Infinity -0.2"', '-Infinity'),
    # C's strtod (MuJoCo's reading) has forms Python's float() has not: 'nan(n-chars)' compiled into a NaN (with a
    # warning on stdout) while float() refused it, so the word passed; a hexadecimal float too large for a double
    ('stiffness="10"', 'stiffness="nan(123)"', r'nan\(123\)'),
    ('mass="1"', 'mass="NaN()"', r'NaN\(\)'),
    ('mass="1"', 'mass="0x1p5000"', '0x1p5000'),
])
def test_a_number_that_is_not_finite_is_refused_before_mujoco_reads_it(tmp_path, capfd, old, new, word):
    """MuJoCo compiles 'nan' with a warning on stdout (and 'inf' silently, into a NaN equilibrium residual): the
    text is refused first, naming the element, the attribute and the word, and nothing is printed."""
    with pytest.raises(MjcfClassError, match=f"{new.split('=')[0]}=.*'{word}' is not a finite number") as refused:
        load_model(write(tmp_path, mjcf(body=BODY.replace(old, new))))
    assert '\n' not in str(refused.value)
    assert capfd.readouterr() == ('', '')


def test_words_are_read_as_c_reads_them():
    assert math.isnan(c_number('nan(abc_1)')) and math.isnan(c_number('-NAN'))
    assert c_number('0x1p-1') == 0.5 and c_number('-0x1p5000') == -math.inf and c_number('1e400') == math.inf
    assert c_number('2.5') == 2.5
    assert [c_number(w) for w in ('hinge', 'nan(', 'nanx', '0xg', 'true')] == [None] * 5


def test_names_that_read_as_numbers_are_names():
    check_expanded_size(mjcf(body=BODY.replace('name="swing"', 'name="inf"'), actuator='<actuator><motor '
                             'name="nan" joint="inf"/></actuator>'))


def test_a_small_replicate_passes_the_size_check():
    check_expanded_size(NESTED_REPLICATE.replace('count="200"', 'count="10"'))       # 1000 joints, 1000 bodies


def test_unknown_element_is_refused(tmp_path):
    with pytest.raises(MjcfClassError, match=r'MuJoCo cannot compile .*unrecognized'):
        load_model(write(tmp_path, mjcf(extra='<spaceship/>')))


def test_a_directory_is_refused(tmp_path):
    with pytest.raises(MjcfClassError, match='not a regular file'):
        load_model(tmp_path)


def test_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / 'pipe.xml'
    os.mkfifo(fifo)
    with pytest.raises(MjcfClassError, match='not a regular file'):
        load_model(fifo)


def test_a_missing_file_is_refused(tmp_path):
    with pytest.raises(MjcfClassError, match='cannot read .*No such file'):
        load_model(tmp_path / 'absent.xml')


def test_an_oversized_file_is_refused_unread(tmp_path):
    path = tmp_path / 'huge.xml'
    with open(path, 'wb') as file:
        file.truncate(MAX_MJCF_BYTES + 1)       # sparse: the size alone refuses it
    with pytest.raises(MjcfClassError, match=f'{MAX_MJCF_BYTES + 1} bytes, more than the {MAX_MJCF_BYTES} an MJCF'):
        load_model(path)


def test_a_nul_byte_is_refused(tmp_path):
    with pytest.raises(MjcfClassError, match='contains a NUL byte at offset 8'):
        load_model(write(tmp_path, b'<mujoco>\0</mujoco>'))


def test_non_utf8_is_refused(tmp_path):
    with pytest.raises(MjcfClassError, match=r'is not UTF-8 \(byte offset 15\)'):
        load_model(write(tmp_path, b'<mujoco model="\xff"/>'))


@pytest.mark.parametrize('name', EXAMPLES)
def test_examples_are_in_the_class(name):
    model = load_model(PARAMS / f'{name}.xml')
    check_class(model)
    assert model.opt.timestep == 0.002 and model.opt.integrator == int(mujoco.mjtIntegrator.mjINT_EULER)
    assert model.nu == model.njnt


def test_committed_chains_are_the_generator_output():
    three = linear_chain_mjcf(CHAIN_3MASS['masses'], CHAIN_3MASS['k_linear'], 0.002, 'chain_3mass_linear')
    assert (PARAMS / 'chain_3mass_linear.xml').read_text() == three
    hundred = repeated_chain(100)
    assert (PARAMS / 'chain_100mass_linear.xml').read_text() == linear_chain_mjcf(
        hundred['masses'], hundred['k_linear'], 0.002, 'chain_100mass_linear')


def test_chain_positions_are_absolute_and_springs_linear():
    model = load_model(PARAMS / 'chain_3mass_linear.xml')
    data = mujoco.MjData(model)
    data.qpos[:] = [0.1, 0.3, -0.2]
    mujoco.mj_forward(model, data)
    delta = np.array([0.1, 0.2, -0.5])            # stretches q_i - q_{i-1}, q_0 = 0 the wall
    tension = np.array(CHAIN_3MASS['k_linear']) * delta
    assert np.allclose(data.qfrc_passive, -tension + np.append(tension[1:], 0), rtol=0, atol=1e-12)
    assert np.allclose(model.body_mass[1:], CHAIN_3MASS['masses'])
