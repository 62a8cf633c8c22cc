"""A batch of plants of one structure as one pytree with a leading member axis, and the vmap axes that go with it.

`stacked_plants(members)` stacks the plant arrays (plant_sim.dynamics.plant_arrays) of members of one plant family:
every array that can differ between members gets a leading member axis; the timestep (and an MJCF tree's static
structure) must be the same for all and stays unbatched. `member_axes(plants)` is the `in_axes` of jax.vmap over
such a batch, or None when `plants` is one plant, not a batch. `with_first_member(plant, batch)` puts one more plant
in front of a batch (training puts the nominal plant there, engine.family_batch). For an MJCF batch the certificate
constants (eta, K) of the stacked pytree are the smallest eta and NaN for K: they are read per member
(plant_sim.dynamics.plant_eta on the members themselves), never from a batch.
"""
from __future__ import annotations

import numpy as np

from plant_sim.dynamics import ChainArrays, MjcfArrays, plant_arrays

CHAIN_MEMBER_AXES = ChainArrays(0, 0, 0, 0, None)


def stacked_plants(members):
    """The members (ChainDescriptions, MjcfDescriptions or family.MjcfMembers of one size, timestep and, for MJCF,
    one tree structure) as one ChainArrays / MjcfArrays with a leading member axis; ValueError otherwise."""
    if not members:
        raise ValueError('stacked_plants: no members')
    arrays = [plant_arrays(m) for m in members]
    timesteps = {float(a.timestep) for a in arrays}
    if len(timesteps) != 1:
        raise ValueError(f'stacked_plants: the members have different timesteps {sorted(timesteps)}')
    if isinstance(arrays[0], ChainArrays):
        return ChainArrays(*(np.stack([getattr(a, f) for a in arrays]) for f in ('masses', 'k_linear', 'k_cubic',
                                                                                 'damping')), timesteps.pop())
    structures = {a.tree.structure for a in arrays}
    if len(structures) != 1:
        raise ValueError('stacked_plants: the MJCF members have different tree structures')
    first = arrays[0].tree
    fields = {name: np.stack([np.asarray(getattr(a.tree, name)) for a in arrays])
              for name in first._fields if name not in ('timestep', 'structure')}
    tree = first._replace(**fields)
    n = first.jnt_stiffness.shape[0]
    return MjcfArrays(tree, min(float(a.eta) for a in arrays), np.full((n, n), np.nan), timesteps.pop())


def with_first_member(first, batch):
    """The batch `batch` (from stacked_plants) with the plant arrays `first` (one plant of the same kind, size,
    timestep and tree structure) prepended as member 0; ValueError otherwise."""
    if float(first.timestep) != float(batch.timestep):
        raise ValueError(f'with_first_member: timestep {float(first.timestep)} against the batch\'s '
                         f'{float(batch.timestep)}')
    if isinstance(batch, ChainArrays) and isinstance(first, ChainArrays):
        return ChainArrays(*(np.concatenate([np.asarray(getattr(first, f))[None], np.asarray(getattr(batch, f))])
                             for f in ('masses', 'k_linear', 'k_cubic', 'damping')), batch.timestep)
    if not (isinstance(batch, MjcfArrays) and isinstance(first, MjcfArrays)) or \
            first.tree.structure != batch.tree.structure:
        raise ValueError('with_first_member: the plant is not of the batch\'s kind and tree structure')
    fields = {name: np.concatenate([np.asarray(getattr(first.tree, name))[None], np.asarray(getattr(batch.tree, name))])
              for name in batch.tree._fields if name not in ('timestep', 'structure')}
    return MjcfArrays(batch.tree._replace(**fields), min(float(first.eta), float(batch.eta)), batch.stiffness,
                      batch.timestep)


def member_axes(plants):
    """jax.vmap's in_axes for a batch from stacked_plants (one member per index of the leading axis); None when
    `plants` is a single plant."""
    if isinstance(plants, ChainArrays):
        return CHAIN_MEMBER_AXES if np.ndim(plants.masses) == 2 else None
    tree = plants.tree
    if np.ndim(tree.body_mass) != 2:
        return None
    axes = tree._replace(**{name: 0 for name in tree._fields if name not in ('timestep', 'structure')},
                         timestep=None)
    return MjcfArrays(axes, None, None, None)
