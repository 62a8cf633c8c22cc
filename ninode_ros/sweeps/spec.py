"""A sweep specification (YAML) and the grid of trials it names. No Ray here: this is plain validation.

    plants: [plant_3mass.yaml, plant_arm_3link.yaml]    # plant files (a chain or an MJCF model), relative to SPEC
    families: [family_3mass.yaml]                       # optional: train for a plant family (chains)
    kinds: [ninode, linear_ni]                          # any of ninode, linear_ni, ppf, lstm
    r: [0.5, 1.0]                                       # q0 = r * the plant's initial state (default [1.0])
    seeds: [0, 1]                                       # initial-weight seeds (default [0])
    ninode_variant: stiffness_scaled                    # or paper (default stiffness_scaled, as `ninode train`)
    training: {steps: 200, learning_rate: [0.02, 0.04]} # TrainConfig fields for every kind; a list is a grid axis
    training_per_kind: {lstm: {learning_rate: 0.01}}    # per-kind fields, over `training`
    family_batch: 8                                     # members per step for a family (default 8)

The grid is every (plant or family) x kind x r x seed x combination of the listed training values. A trial is one
controller trained at one r from r times its plant's initial state (the experiment's convention), so its row has
the experiment's schema (training.experiment). A trial's key is a hash of everything that fixes its result (the
plant file's content hash, the kind, r, the seed, the training values, the variant, the family settings), so a
rerun of the same spec finds its finished trials and an edited spec trains only what changed.

Bad input is refused with one line naming the file and the key (SweepSpecError): unknown keys, wrong types, r that
is not positive and finite, seeds outside [0, 2^31), a training value of the wrong type or out of its range, a grid
of more than MAX_TRIALS trials, a plant or family file that does not load.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from pathlib import Path

from ninode_ros.model.ninode import STIFFNESS_SCALED
from ninode_ros.text import clip
from ninode_ros.training import engine
from ninode_ros.training.experiment import TRAINED_KINDS
from plant_sim.chain import PlantDescriptionError
from plant_sim.family import load_family
from plant_sim.parameter_file import ParameterFileError, load_plain_yaml, read_file_bytes
from plant_sim.plant_file import load_plant

MAX_SPEC_BYTES = 64 * 1024
MAX_TRIALS = 10_000
MAX_SEED, MAX_STEPS, MAX_HORIZON, R_RANGE = engine.MAX_SEED, engine.MAX_STEPS, engine.MAX_HORIZON, engine.R_RANGE
MAX_FAMILY_BATCH = 4096
CHECKPOINT_EVERY = 20        # a trial's default gradient steps between checkpoints (what a retry redoes at most)
VARIANTS = ('stiffness_scaled', 'paper')
KEYS = ('plants', 'families', 'kinds', 'r', 'seeds', 'ninode_variant', 'training', 'training_per_kind',
        'family_batch')
TRAIN_FIELDS = {f.name: f.type for f in dataclasses.fields(engine.TrainConfig)}


class SweepSpecError(ValueError):
    """A sweep spec that cannot be used; the message names the file, the key and the problem."""


@dataclasses.dataclass(frozen=True)
class Trial:
    """One controller to train. plant_file / family_file: absolute paths (exactly one set); plant_hash: the plant's
    (or the family file's) content hash at load; label: the file as the spec names it; train_values: sorted (field,
    value) pairs merged over the kind's defaults."""

    plant_file: str | None
    family_file: str | None
    plant_hash: str
    label: str
    kind: str
    r: float
    seed: int
    train_values: tuple
    variant: str
    family_batch: int

    def key(self) -> str:
        """sha256 of every field that fixes the result (the label and file paths are only names)."""
        fields = {'plant_hash': self.plant_hash, 'family': self.family_file is not None, 'kind': self.kind,
                  'r': repr(float(self.r)), 'seed': self.seed, 'train_values': [list(v) for v in self.train_values],
                  'variant': self.variant if self.kind == 'ninode' else None,
                  'family_batch': self.family_batch if self.family_file is not None else None}
        if self.family_file is not None:
            # family training returns the iterate best on its validation batch (engine); a trial trained when it
            # returned the best random batch's iterate has another key, so a rerun retrains it instead of keeping it
            fields['best_iterate'] = 'validation_batch'
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()

    @property
    def name(self) -> str:
        """A readable, unique folder name: <plant>-<kind>-r<r>-s<seed>-<key prefix>."""
        return f'{Path(self.label).stem}-{self.kind}-r{self.r:g}-s{self.seed}-{self.key()[:10]}'.replace('.', 'p')

    def controller_overrides(self) -> dict:
        return dict(STIFFNESS_SCALED) if self.kind == 'ninode' and self.variant == 'stiffness_scaled' else {}


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    path: str
    trials: tuple


def _fail(path, message: str):
    raise SweepSpecError(f'{path}: {message}')


def _list(path, doc: dict, key: str, default=None) -> list:
    value = doc.get(key, default)
    if value is None:
        return []
    if not isinstance(value, list) or not value:
        _fail(path, f'{key}: expected a non-empty list, got {clip(repr(value), 60, one_line=True)}')
    return value


def _number(path, where: str, value, low: float, high: float, integer: bool = False):
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        _fail(path, f'{where} = {clip(repr(value), 60, one_line=True)}: expected '
                    f'{"an integer" if integer else "a number"}')
    if not (math.isfinite(value) and low <= value <= high):
        _fail(path, f'{where} = {clip(repr(value), 60, one_line=True)}: expected {low:g} to {high:g}')
    return value if integer else float(value)


def _train_value(path, where: str, name: str, value):
    """A TrainConfig field's value checked for its type and a sane range (the config checks the rest)."""
    if name == 'member_cvar':
        return _number(path, where, value, 0.0, 0.999)
    if name == 'nominal_weight':
        return _number(path, where, value, 0.0, 1.0)
    if name not in TRAIN_FIELDS:
        _fail(path, f'{where}: unknown training field {clip(repr(name), 40)}; known: {", ".join(sorted(TRAIN_FIELDS))}')
    kind = TRAIN_FIELDS[name]
    if kind == 'str':
        if not isinstance(value, str):
            _fail(path, f'{where} = {clip(repr(value), 60, one_line=True)}: expected a string')
        return value
    if kind == 'int':
        high = {'horizon': MAX_HORIZON}.get(name, MAX_STEPS)
        return _number(path, where, value, 1 if name == 'horizon' else 0, high, integer=True)
    return _number(path, where, value, 0.0, 1e6)


def _training_axes(path, where: str, mapping) -> dict:
    """{field: [values]} from a training mapping (a scalar is a one-value axis)."""
    if not isinstance(mapping, dict):
        _fail(path, f'{where}: expected a mapping of training fields')
    axes = {}
    for name, value in mapping.items():
        values = value if isinstance(value, list) else [value]
        if not values:
            _fail(path, f'{where}.{name}: an empty list')
        axes[str(name)] = [_train_value(path, f'{where}.{name}', str(name), v) for v in values]
    return axes


def load_spec(path) -> SweepSpec:
    """The validated spec and its trials in grid order (module docstring). SweepSpecError for any bad input."""
    where = str(path)
    try:
        doc = load_plain_yaml(read_file_bytes(path, MAX_SPEC_BYTES, 'a sweep spec'), path)
    except ParameterFileError as e:
        raise SweepSpecError(clip(str(e), 300, one_line=True)) from None
    if not isinstance(doc, dict):
        _fail(where, 'expected a mapping with keys ' + ', '.join(KEYS))
    unknown = sorted(str(k) for k in set(doc) - set(KEYS))
    if unknown:
        _fail(where, f'unknown key(s) {clip(repr(unknown), 80)}; known: {", ".join(KEYS)}')
    base = Path(path).resolve().parent
    plants = [(_file(where, 'plants', p, base), p) for p in _list(where, doc, 'plants')]
    families = [(_file(where, 'families', p, base), p) for p in _list(where, doc, 'families')]
    if not plants and not families:
        _fail(where, 'needs plants or families (a list of files)')
    kinds = _list(where, doc, 'kinds')
    if not kinds:
        _fail(where, f'kinds: missing; expected a list of {", ".join(TRAINED_KINDS)}')
    for kind in kinds:
        if kind not in TRAINED_KINDS:
            _fail(where, f'kinds: {clip(repr(kind), 40)} is not one of {", ".join(TRAINED_KINDS)}')
    r_values = [_number(where, 'r', r, *R_RANGE) for r in _list(where, doc, 'r', [1.0])]
    seeds = [_number(where, 'seeds', s, 0, MAX_SEED, integer=True) for s in _list(where, doc, 'seeds', [0])]
    variant = doc.get('ninode_variant', 'stiffness_scaled')
    if variant not in VARIANTS:
        _fail(where, f'ninode_variant = {clip(repr(variant), 40)}: expected one of {", ".join(VARIANTS)}')
    family_batch = _number(where, 'family_batch', doc.get('family_batch', 8), 1, MAX_FAMILY_BATCH, integer=True)
    common = _training_axes(where, 'training', doc.get('training') or {})
    per_kind_doc = doc.get('training_per_kind') or {}
    if not isinstance(per_kind_doc, dict) or set(per_kind_doc) - set(TRAINED_KINDS):
        _fail(where, f'training_per_kind: expected a mapping from {", ".join(TRAINED_KINDS)} to training fields')
    per_kind = {k: _training_axes(where, f'training_per_kind.{k}', v) for k, v in per_kind_doc.items()}
    for family_field in ('member_cvar', 'nominal_weight', 'validation_every'):
        if (family_field in common or any(family_field in v for v in per_kind.values())) and not families:
            _fail(where, f'training.{family_field}: only for families')

    sources = [(p, None, _plant_hash(where, 'plants', p), label) for p, label in plants]
    sources += [(None, f, _plant_hash(where, 'families', f, family=True), label) for f, label in families]
    count = len(sources) * sum(math.prod(len(v) for v in {**common, **per_kind.get(k, {})}.values())
                               for k in kinds) * len(r_values) * len(seeds)
    if count > MAX_TRIALS:
        _fail(where, f'the grid has {count} trials, more than {MAX_TRIALS}; split the sweep')
    trials = []
    for plant_file, family_file, plant_hash, label in sources:
        for kind in kinds:
            axes = {**common, **per_kind.get(kind, {})}
            names = sorted(axes)
            for values in itertools.product(*(axes[name] for name in names)):
                overrides = dict(zip(names, values))
                merged = {**engine.train_config_values(kind), 'checkpoint_every': CHECKPOINT_EVERY, **overrides}
                try:
                    engine.TrainConfig.from_dict(merged)
                except (ValueError, TypeError) as e:
                    _fail(where, f'training for {kind}: {clip(str(e), 200, one_line=True)}')
                for r in r_values:
                    for seed in seeds:
                        trials.append(Trial(plant_file, family_file, plant_hash, label, kind, float(r), int(seed),
                                            tuple(sorted(merged.items())), variant, int(family_batch)))
    names = [t.name for t in trials]
    if len(set(names)) != len(names):
        _fail(where, 'two entries name the same trial (a plant or value listed twice?)')
    return SweepSpec(where, tuple(trials))


def _file(where: str, key: str, value, base: Path) -> str:
    if not isinstance(value, str) or not value:
        _fail(where, f'{key}: {clip(repr(value), 60, one_line=True)} is not a file name')
    return str((base / value).resolve())


def _plant_hash(where: str, key: str, path: str, family: bool = False) -> str:
    """The content hash of the plant (PlantDescription.content_hash) or family (PlantFamily.content_hash) the file
    holds; loads the file, so a file that does not load is refused here, before any trial starts."""
    try:
        return (load_family(path) if family else load_plant(path)).content_hash()
    except (PlantDescriptionError, OSError) as e:
        raise SweepSpecError(f'{where}: {key}: {clip(str(e), 300, one_line=True)}') from None


def trial_plant(trial: Trial):
    """(nominal plant description, family or None) of a trial, loaded from its file."""
    if trial.family_file is not None:
        family = load_family(trial.family_file)
        return family.nominal, family
    return load_plant(trial.plant_file), None
