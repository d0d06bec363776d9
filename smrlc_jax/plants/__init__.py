"""Robot models behind one interface (``Plant``) with separate parameter pytrees."""

from smrlc_jax.plants.base import Plant, christoffel_coriolis, lagrangian_plant, viscous_coulomb
from smrlc_jax.plants.planar2 import PLANAR2, PLANAR2_LAGRANGIAN, Planar2Params
from smrlc_jax.plants.rtz import RTZ, RTZ_LAGRANGIAN, RTZParams

PLANTS = {p.name: p for p in (RTZ, RTZ_LAGRANGIAN, PLANAR2, PLANAR2_LAGRANGIAN)}
"""Plants by the name a config uses."""

__all__ = [
    "PLANTS",
    "PLANAR2",
    "PLANAR2_LAGRANGIAN",
    "Planar2Params",
    "Plant",
    "RTZ",
    "RTZ_LAGRANGIAN",
    "RTZParams",
    "christoffel_coriolis",
    "lagrangian_plant",
    "viscous_coulomb",
]
