"""Plant files: a ROS 2 parameter file for the plant node that describes either a chain or an MJCF model.

    plant: {ros__parameters: {chain: {masses: [...], k_linear: [...], ...}}}        # plant_sim.chain
    plant: {ros__parameters: {model: {mjcf: arm.xml, initial_positions: [...]}}}    # plant_sim.mjcf_plant

The file is read as rcl reads it for the plant node (plant_sim.parameter_file), so `ninode certify`, the controller
node, `ninode session` and the plant node see one plant. A file with both `chain.*` and `model.*`, or neither, is
refused. `load_plant` is the one entry point; `plant_from_dict` rebuilds a description from a plant report or a
recording (the MJCF text inline). `load_imperfections` reads the file's optional `imperfections.*` (what the plant
node adds to the model: plant_sim.imperfections).
"""
from __future__ import annotations

from pathlib import Path

from plant_sim.chain import (
    FAMILY_NODE_NAME,
    MAX_PLANT_FILE_BYTES,
    PLANT_NODE_NAME,
    ChainDescription,
    PlantDescriptionError,
    chain_from_dict,
)
from plant_sim.imperfections import PREFIX, Imperfections, imperfections_from_parameters
from plant_sim.mjcf_plant import MjcfDescription, mjcf_from_dict, mjcf_from_parameters
from plant_sim.parameter_file import ParameterFileError, fully_qualified, nested, read_parameters

PlantDescription = ChainDescription | MjcfDescription
PLANT_KINDS = ('chain', 'model')


def plant_from_parameters(params: dict, base_directory, where: str = 'plant') -> PlantDescription:
    """The plant from the plant node's nested parameters ({'chain': {...}} or {'model': {...}}); a relative MJCF
    path is resolved against `base_directory`. PlantDescriptionError naming `where` and the field otherwise."""
    kinds = [kind for kind in PLANT_KINDS if params.get(kind) is not None]
    if len(kinds) != 1:
        found = 'both chain.* and model.*' if kinds else 'neither chain.* nor model.*'
        raise PlantDescriptionError(f'{where}: {found} parameters; a plant is a chain (chain.masses, ...) or an MJCF '
                                    'model (model.mjcf)')
    try:
        if kinds == ['chain']:
            return chain_from_dict(params['chain'])
        return mjcf_from_parameters(params['model'], base_directory)
    except PlantDescriptionError as e:
        raise type(e)(f'{where}: {e}') from None


def load_plant(path, node_name: str = PLANT_NODE_NAME, namespace: str = '/') -> PlantDescription:
    """The plant that the plant node `namespace/node_name` simulates when started with this parameter file: the
    values rcl gives that node, validated; PlantDescriptionError naming the file and the field otherwise."""
    try:
        params = nested(read_parameters(path, fully_qualified(node_name, namespace), MAX_PLANT_FILE_BYTES))
    except ParameterFileError as e:
        raise PlantDescriptionError(str(e)) from None
    return plant_from_parameters(params, Path(path).parent, str(path))


def files_read(path) -> tuple[str, ...]:
    """The files that loading the plant or family file `path` reads: the file itself, for a family its nominal plant
    file, and the MJCF model the plant file names (resolved as load_plant and load_family resolve them). What cannot
    be read or named is left out: the loaders report it. For refusing an output that would overwrite an input
    (parameter_file.output_file_problem)."""
    nominal = _named_file(path, FAMILY_NODE_NAME, 'plant')
    plant = path if nominal is None else nominal
    return tuple(str(p) for p in (path, nominal, _named_file(plant, PLANT_NODE_NAME, 'model', 'mjcf'))
                 if p is not None)


def _named_file(path, node: str, *keys: str):
    """The path (relative to `path`'s folder) that the file's parameters for `node` give at keys, or None."""
    try:
        value = nested(read_parameters(path, fully_qualified(node), MAX_PLANT_FILE_BYTES))
    except (ParameterFileError, ValueError, OSError):
        return None
    for key in keys:
        value = value.get(key) if isinstance(value, dict) else None
    return Path(path).parent / value if isinstance(value, str) and value else None


def load_imperfections(path, plant: PlantDescription, node_name: str = PLANT_NODE_NAME,
                       namespace: str = '/') -> Imperfections:
    """The imperfections (plant_sim.imperfections) that the plant node `namespace/node_name` adds to `plant` when
    started with this parameter file: its `imperfections.*` values, validated (ImperfectionError naming the
    parameter); none when the file sets none."""
    try:
        flat = read_parameters(path, fully_qualified(node_name, namespace), MAX_PLANT_FILE_BYTES)
    except ParameterFileError as e:
        raise PlantDescriptionError(str(e)) from None
    values = {name[len(PREFIX):]: value for name, value in flat.items() if name.startswith(PREFIX)}
    return imperfections_from_parameters(values, plant.joint_names, plant.timestep)


def plant_from_dict(doc) -> PlantDescription:
    """A description from its to_dict() form (plant report, recording): MJCF if it carries `mjcf_text`."""
    if isinstance(doc, dict) and 'mjcf_text' in doc:
        return mjcf_from_dict(doc)
    return chain_from_dict(doc)
