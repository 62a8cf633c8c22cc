"""The controller interface every other module uses (docs/architecture.md): one pytree type, six functions.

`ControllerParams` is a JAX pytree: static aux data (kind, config), children the weights dict. `jax.jit(step)` works
directly (kind and config are static, hashable), and `jax.grad` with respect to params gives a ControllerParams of
gradients. kinds: 'ninode', 'linear_ni', 'ppf' (certified), 'lstm' (no guarantee).

Cost: a step first turns the free weights into the matrices it multiplies by (Cayley maps for the NINODE; the
"explicit weights"). `prepare(params)` does that once and gives a `PreparedController` that `step`, `storage`,
`output` and `vector_field` accept in place of params, with identical results. Call it once per rollout (outside the
lax.scan; gradients flow through it to params) or once when a node loads its controller.
"""
from __future__ import annotations

import dataclasses
import typing

import jax
import jax.numpy as jnp
import numpy as np

from ninode_ros.model import certificate as certificate_module
from ninode_ros.model import linear_ni, lstm, ninode, ppf
from ninode_ros.model.certificate import Certificate

FAMILIES = {'ninode': ninode, 'linear_ni': linear_ni, 'ppf': ppf, 'lstm': lstm}
CONFIG_TYPES = {'ninode': ninode.NinodeConfig, 'linear_ni': linear_ni.LinearNIConfig, 'ppf': ppf.PPFConfig,
                'lstm': lstm.LSTMConfig}
KINDS = tuple(FAMILIES)
# Bounds on a config's sizes, so that a finite but absurd value in a file or --config is refused with one line
# instead of exhausting memory or unrolling a graph for hours (the paper's NINODE has 4 643 weights).
MAX_CONFIG_INTEGER = 100_000          # any integer field (sizes, counts)
MAX_CONFIG_LIST = 32                  # the length of a list of layer widths (each entry is a layer, unrolled)
MAX_CONTROLLER_WEIGHTS = 2_000_000    # the number of weights the config implies (counted without allocating them)


class _KindConfigPytree:
    """A JAX pytree of kind (str) and config (the family's frozen config dataclass) as static aux data -- hashable,
    so jit treats them as compile-time constants -- and one child, the attribute the subclass names in `_child`.
    A subclass is registered with JAX when it is defined; its __init__ takes (kind, config, child)."""

    _child: typing.ClassVar[str]

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        jax.tree_util.register_pytree_node_class(cls)

    def tree_flatten(self):
        return (getattr(self, self._child),), (self.kind, self.config)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(aux[0], aux[1], children[0])

    def __repr__(self):
        return f'{type(self).__name__}(kind={self.kind!r}, config={self.config!r})'


class ControllerParams(_KindConfigPytree):
    """kind (str), config (the family's frozen config dataclass), weights (nested dict of arrays)."""

    _child = 'weights'

    def __init__(self, kind: str, config, weights: dict):
        self.kind = kind
        self.config = config
        self.weights = weights


class PreparedController(_KindConfigPytree):
    """A controller's explicit weights (`prepare(params)`): static aux (kind, config), children the explicit weights."""

    _child = 'explicit'

    def __init__(self, kind: str, config, explicit):
        self.kind = kind
        self.config = config
        self.explicit = explicit


def _family(kind: str):
    if kind not in FAMILIES:
        raise ValueError(f'unknown controller kind {kind!r}; known: {list(KINDS)}')
    return FAMILIES[kind]


def _optional_field(field) -> bool:
    """A field left out of files and hashes while it holds its default: one whose default is the empty list (ROS
    parameter files cannot hold empty arrays) or one marked `omitted_at_default` in its metadata -- so that files
    written before the field existed keep their hash."""
    return field.default == () or bool(field.metadata.get('omitted_at_default'))


def config_dict(config) -> dict:
    """A config as a plain dict (tuples as lists), the layout of the parameter file's `config` namespace; an optional
    field at its default (the NINODE's empty design_stiffness, jr_rank 0) is left out."""
    return {f.name: (list(v) if isinstance(v, tuple) else v)
            for f in dataclasses.fields(config) for v in [getattr(config, f.name)]
            if not (_optional_field(f) and v == f.default)}


def _convert(kind: str, name: str, value, annotation, strict: bool):
    """value as the field's type; strict (files) refuses ints for floats, lenient (init) converts them."""
    where = f'{kind} config.{name}'
    origin = typing.get_origin(annotation)
    if origin is tuple:
        element = typing.get_args(annotation)[0]
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ValueError(f'{where}: expected a list, got {value!r}')
        if element is int and len(value) > MAX_CONFIG_LIST:
            raise ValueError(f'{where}: {len(value)} layers, at most {MAX_CONFIG_LIST}')
        return tuple(_convert(kind, f'{name}[{i}]', v, element, strict) for i, v in enumerate(value))
    if annotation is bool:
        if not isinstance(value, bool):
            raise ValueError(f'{where}: expected true/false, got {value!r}')
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f'{where}: expected an integer, got {value!r}')
        if value > MAX_CONFIG_INTEGER:
            raise ValueError(f'{where} = {value}: at most {MAX_CONFIG_INTEGER}')
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (float, int)) or (strict and not isinstance(value, float)):
            raise ValueError(f'{where}: expected a floating-point number (written with a decimal point), got {value!r}')
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ValueError(f'{where}: expected a string, got {value!r}')
        return value
    raise TypeError(f'{where}: unsupported config field type {annotation}')


def make_config(kind: str, values: dict, eta=None, strict: bool = False, stiffness=None):
    """The family's validated config from a dict. strict=True (parameter files): every field present with its exact
    type (an empty optional list may be absent). strict=False (init): missing fields take their defaults (m: max(6,
2n)) and `eta`
    becomes eta_design; for the NINODE, design_stiffness = 'plant' takes the plant's stiffness matrix `stiffness`, and
    with a design stiffness eta_design is the plant's eta_S (1 for 'plant'). Raises ValueError naming the field."""
    _family(kind)
    cls = CONFIG_TYPES[kind]
    if not isinstance(values, dict):
        raise ValueError(f'{kind} config: expected a mapping, got {type(values).__name__}')
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ValueError(f'{kind} config: unknown field(s) {unknown}; known: {names}')
    values = dict(values)
    if not strict and 'm' in hints and 'm' not in values and isinstance(values.get('n'), int):
        values['m'] = max(6, 2 * values['n'])     # the paper's m = 2n = 6 for n = 3; C2 needs m >= n
    if not strict and 'jr_rank' in hints and 'jr_rank' not in values and isinstance(values.get('m'), int):
        values['jr_rank'] = ninode.default_jr_rank(values['m'])
    if not strict and 'eta_design' in hints:
        if 'eta_design' in values:
            raise ValueError(f'{kind} config: eta_design comes from the eta argument of init_controller, '
                             'do not put it in the config')
        if eta is None:
            raise ValueError(f'{kind}: init_controller needs the plant eta (plant_sim.dynamics.plant_eta)')
        values['eta_design'] = float(eta)
        design = values.get('design_stiffness')
        if design is not None and not (isinstance(design, (list, tuple)) and len(design) == 0):
            if stiffness is None:
                raise ValueError(f'{kind} config.design_stiffness: the stiffness-scaled variant needs the plant '
                                 'stiffness matrix (plant_sim.dynamics.plant_stiffness)')
            if isinstance(design, str):
                if design != 'plant':
                    raise ValueError(f"{kind} config.design_stiffness = {design!r}: 'plant' or a list of n * n numbers")
                design = [float(v) for v in np.asarray(stiffness, dtype=float).ravel()]
            values['design_stiffness'] = design
            values['eta_design'] = ninode.scaled_plant_constant(design, stiffness)
    required = [f.name for f in dataclasses.fields(cls)
                if (strict and not _optional_field(f))
                or (f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)]
    missing = [name for name in required if name not in values]
    if missing:
        raise ValueError(f'{kind} config: missing field(s) {missing}')
    converted = {name: _convert(kind, name, value, hints[name], strict) for name, value in values.items()}
    config = cls(**converted)
    weights = weight_count(kind, config)
    if weights > MAX_CONTROLLER_WEIGHTS:
        raise ValueError(f'{kind} config: {weights} weights, at most {MAX_CONTROLLER_WEIGHTS} (smaller m, widths or '
                         'hidden sizes)')
    return config


def with_config_values(params: ControllerParams, values: dict) -> ControllerParams:
    """The same weights under the config with `values` replaced, checked as a file's config is (make_config,
    strict); ValueError naming the field otherwise. For fields that leave the weights' shapes alone (substeps)."""
    if not values:
        return params
    config = make_config(params.kind, {**config_dict(params.config), **values}, strict=True)
    if weight_count(params.kind, config) != weight_count(params.kind, params.config):
        raise ValueError(f'{params.kind} config: {sorted(values)} would change the weights\' shapes')
    return ControllerParams(params.kind, config, params.weights)


def weight_count(kind: str, config) -> int:
    """The number of weights a controller of this kind and config has, from the shapes init would give (traced
    abstractly: nothing is allocated, so an absurd config costs nothing to count)."""
    shapes = jax.eval_shape(lambda: _family(kind).init(jax.random.PRNGKey(0), config))
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(shapes))


def init_controller(kind: str, config: dict, key, eta: float | None, stiffness=None) -> ControllerParams:
    """Randomly initialised controller of `kind` whose certificate holds for plants with constant >= rho^2 eta
    (certified kinds; in particular for the plant with this eta). config: dict of the family's config fields
    (at least 'n'); key: a jax PRNG key or an int seed; eta: the plant constant (unused by lstm); stiffness: the
    plant's stiffness matrix (plant_sim.dynamics.plant_stiffness), needed for a NINODE with design_stiffness."""
    family = _family(kind)
    cfg = config if isinstance(config, CONFIG_TYPES[kind]) else make_config(kind, config, eta, stiffness=stiffness)
    if isinstance(key, int):
        key = jax.random.PRNGKey(key)
    return ControllerParams(kind, cfg, family.init(key, cfg))


def prepare(params: ControllerParams) -> PreparedController:
    """The explicit weights of params, computed once (see the module docstring). Differentiable."""
    if isinstance(params, PreparedController):
        return params
    family = _family(params.kind)
    return PreparedController(params.kind, params.config, family.explicit_weights(params.config, params.weights))


def initial_state(params) -> jnp.ndarray:
    """The controller's rest state x2 = 0, shape (state_dim,)."""
    return jnp.zeros(params.config.state_dim)


def _check_shapes(params, x2, q=None):
    if jnp.shape(x2) != (params.config.state_dim,):
        raise ValueError(f'{params.kind}: controller state x2 must have shape ({params.config.state_dim},), '
                         f'got {jnp.shape(x2)}')
    if q is not None and jnp.shape(q) != (params.config.n,):
        raise ValueError(f'{params.kind}: measured positions q must have shape ({params.config.n},), '
                         f'got {jnp.shape(q)}')


def step(params, x2, q, z, h):
    """THE step: advance x2 over h with q (and z) held, by the configured integrator; force = C2(x2_next).
    Returns (x2_next, force). params: ControllerParams or PreparedController."""
    _check_shapes(params, x2, q)
    prepared = prepare(params)
    return _family(params.kind).step(params.config, prepared.explicit, jnp.asarray(x2), jnp.asarray(q), z, h)


def storage(params, x2):
    """H2(x2), the controller's storage (0 for lstm)."""
    _check_shapes(params, x2)
    return _family(params.kind).storage(params.config, prepare(params).explicit, jnp.asarray(x2))


def output(params, x2):
    """y2 = C2(x2), the force the controller applies at state x2."""
    _check_shapes(params, x2)
    return _family(params.kind).output(params.config, prepare(params).explicit, jnp.asarray(x2))


def vector_field(params, x2, q, z=None):
    """The continuous-time controller dynamics x2' = f(x2, q, z) (certified kinds only; the LSTM is discrete)."""
    if params.kind not in certificate_module.CERTIFIED_FAMILIES:
        raise ValueError(f'{params.kind}: no continuous-time vector field (a discrete-time controller)')
    _check_shapes(params, x2, q)
    return _family(params.kind).vector_field(params.config, prepare(params).explicit, jnp.asarray(x2),
                                             jnp.asarray(q), z)


def certificate(params: ControllerParams, eta: float, stiffness=None) -> Certificate | None:
    """The certificate against a plant with constant eta and stiffness matrix `stiffness` (needed by the
    stiffness-scaled NINODE only); None for lstm. See ninode_ros.model.certificate."""
    return certificate_module.certificate(params, eta, stiffness)


def compile_tick(params: ControllerParams, h: float, z=None):
    """(tick, x2_initial): the controller's fixed-rate tick, compiled ahead of time for float64 (x2, q).

    tick(x2, q) -> (x2_next, force, H2(x2_next)) is `step` + `storage` with the prepared weights, z and h as
    compile-time constants (two small arguments per call: a third of the dispatch time of passing the weights).
    The ROS controller node and `ninode replay --verify` both run this function, so a replay reproduces the node's
    commands bit for bit.
    """
    prepared = prepare(params)

    def tick(x2, q):
        x2_next, force = step(prepared, x2, q, z, h)
        return x2_next, force, storage(prepared, x2_next)

    x2_initial = np.asarray(initial_state(params))
    compiled = jax.jit(tick).lower(x2_initial, np.zeros(params.config.n)).compile()
    return compiled, x2_initial
