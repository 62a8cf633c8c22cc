"""A batch of plants of one structure as one pytree with a leading member axis, and the vmap axes that go with it.

`stacked_plants(members)` stacks the plant arrays (plant_sim.dynamics.plant_arrays) of members of one plant family:
every array that can differ between members gets a leading member axis; the timestep (and an MJCF tree's static
structure) must be the same for all and stays unbatched. `member_axes(plants)` is the `in_axes` of jax.vmap over
such a batch, or None when `plants` is one plant, not a batch. A member may also be given as its plant arrays
already (training puts the nominal plant's arrays in front of the drawn members, engine.family_batch). For an MJCF
batch the certificate constants (eta, K) of the stacked pytree are the smallest eta and NaN for K: they are read per
member (plant_sim.dynamics.plant_eta on the members themselves), never from a batch.
"""
from __future__ import annotations

import numpy as np

from plant_sim.dynamics import ChainArrays, MjcfArrays, plant_arrays

CHAIN_MEMBER_AXES = ChainArrays(0, 0, 0, 0, None)


def stacked_plants(members):
    """The members (ChainDescriptions, MjcfDescriptions, family.MjcfMembers or their plant arrays, of one size,
    timestep and, for MJCF, one tree structure) as one ChainArrays / MjcfArrays with a leading member axis, in the
    order given; ValueError otherwise (a mix of chain and MJCF members included)."""
    if not members:
        raise ValueError('stacked_plants: no members')
    arrays = [m if isinstance(m, (ChainArrays, MjcfArrays)) else plant_arrays(m) for m in members]
    if len({type(a) for a in arrays}) != 1:
        raise ValueError('stacked_plants: the members mix chain and MJCF plants')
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
