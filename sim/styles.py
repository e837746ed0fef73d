"""City styles: the parameters of each procedural outdoor style, and the train / validation / test split.

Styles are modelled on the paper's seven scenes (New York, Chicago, San Francisco, Las Vegas,
Shenzhen, Suzhou, Shanghai), plus an indoor floor plan (walls, furniture) for 2D navigation at 0.5 m.
The split follows the paper: three styles to train on, three others to test on, the rest to validate.

A new outdoor style is one :class:`StyleParams` entry in :data:`STYLE_PARAMS` plus its name in the
split it belongs to (:data:`TRAIN_STYLES`, :data:`VAL_STYLES` or :data:`TEST_STYLES`; checked at import).
The split tuples are ordered on purpose: a dataset cycles through a split's styles in this order.

The public entry is :mod:`sim.city`, which re-exports everything here.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, kw_only=True)
class StyleParams:
    """How :func:`sim.outdoor.generate_outdoor` lays out one outdoor style (metres, shares in 0..1).

    Ranges ``(lo, hi)`` are drawn uniformly per street, block, lot or building.
    """

    modelled_on: str
    """The paper's scene this style imitates (documentation only)."""
    block_x: tuple[float, float]
    """Width of a street block along x (grid layouts; unused when ``irregular``)."""
    block_y: tuple[float, float]
    """Depth of a street block along y (grid layouts; unused when ``irregular``)."""
    street: tuple[float, float]
    """Street width, kerb to kerb (per street on a grid, per Voronoi cell when ``irregular``)."""
    lot: tuple[float, float]
    """Lot size: blocks are split until lots are about this big (when ``irregular``: the building pitch)."""
    setback: tuple[float, float]
    """Distance from the lot edge to the building."""
    height_p: tuple[float, float, float]
    """Share of buildings below 10 m, 10-30 m and above 30 m (before the ``centre`` weighting)."""
    hmax: float
    """Tallest building: heights above 30 m are log-uniform between 32 m and ``hmax``."""
    types: tuple[float, float, float, float]
    """Relative weights of the footprints: box, L-shape, courtyard, tower on a podium."""
    park_p: float
    """Probability that a lot is a park (lawn and trees) instead of a building."""
    street_trees: float
    """Probability of a tree at each sidewalk slot (every 9 m; otherwise every third slot a street light)."""
    lot_trees: float
    """Trees per 100 m^2 of open lot ground."""
    centre: float = 0.0
    """0: heights independent of position; > 0: a tall core of this strength (the tall share grows by
    ``exp(centre * (w - 0.5))``, ``w`` a Gaussian weight of the distance to the map centre); > 2 also
    makes every third street an 8 m wider boulevard."""
    parking_p: float = 0.0
    """Probability that a lot is a parking lot (painted bays)."""
    water: bool = False
    """Canals along a quarter of the streets and ponds in about 6% of the blocks."""
    irregular: bool = False
    """Voronoi street layout (streets at all angles, rotated buildings) instead of a grid."""
    hills: bool = False
    """Grassy mounds (up to about 14 m) in open ground."""
    materials: tuple[float, float, float, float] = (0.4, 0.25, 0.2, 0.15)
    """Relative weights of the facade materials: concrete, glass, brick, plaster."""


STYLE_PARAMS: dict[str, StyleParams] = {
    "highrise_grid": StyleParams(  # dense high-rise street grid
        modelled_on="New York",
        block_x=(60, 90),
        block_y=(45, 70),
        street=(14, 20),
        lot=(18, 32),
        setback=(0, 1.5),
        height_p=(0.14, 0.32, 0.54),
        hmax=170,
        types=(0.35, 0.2, 0.1, 0.35),
        park_p=0.04,
        street_trees=0.25,
        lot_trees=0.3,
        materials=(0.35, 0.3, 0.25, 0.1),
    ),
    "downtown_mixed": StyleParams(  # mixed downtown, tall core, lower fringe, parks
        modelled_on="Chicago",
        block_x=(80, 120),
        block_y=(80, 120),
        street=(16, 24),
        lot=(20, 40),
        setback=(0, 3),
        height_p=(0.3, 0.36, 0.34),
        hmax=200,
        types=(0.35, 0.2, 0.2, 0.25),
        park_p=0.1,
        street_trees=0.4,
        lot_trees=0.6,
        centre=1.5,
        materials=(0.35, 0.35, 0.15, 0.15),
    ),
    "sprawl_blocks": StyleParams(  # sprawling large blocks, low/mid buildings, parking
        modelled_on="San Francisco",
        block_x=(130, 210),
        block_y=(120, 200),
        street=(18, 26),
        lot=(35, 65),
        setback=(4, 10),
        height_p=(0.5, 0.38, 0.12),
        hmax=60,
        types=(0.5, 0.3, 0.15, 0.05),
        park_p=0.12,
        street_trees=0.35,
        lot_trees=0.5,
        parking_p=0.2,
        materials=(0.45, 0.1, 0.15, 0.3),
    ),
    "midrise_trees": StyleParams(  # dense mid-rise with many trees
        modelled_on="Shenzhen",
        block_x=(60, 100),
        block_y=(60, 100),
        street=(12, 18),
        lot=(18, 30),
        setback=(2, 5),
        height_p=(0.22, 0.52, 0.26),
        hmax=80,
        types=(0.4, 0.25, 0.25, 0.1),
        park_p=0.12,
        street_trees=0.85,
        lot_trees=2.5,
        materials=(0.4, 0.2, 0.1, 0.3),
    ),
    "lowrise_water": StyleParams(  # low-rise courtyards, canals and a lake
        modelled_on="Suzhou",
        block_x=(45, 80),
        block_y=(45, 80),
        street=(8, 14),
        lot=(14, 26),
        setback=(0, 2),
        height_p=(0.6, 0.32, 0.08),
        hmax=45,
        types=(0.3, 0.25, 0.45, 0.0),
        park_p=0.1,
        street_trees=0.4,
        lot_trees=1.2,
        water=True,
        materials=(0.15, 0.05, 0.4, 0.4),
    ),
    "skyscraper_cluster": StyleParams(  # a cluster of very tall towers, wide boulevards, low fringe
        modelled_on="Las Vegas",
        block_x=(90, 140),
        block_y=(90, 140),
        street=(20, 34),
        lot=(30, 60),
        setback=(3, 8),
        height_p=(0.45, 0.17, 0.38),
        hmax=280,
        types=(0.4, 0.1, 0.0, 0.5),
        park_p=0.08,
        street_trees=0.5,
        lot_trees=0.5,
        centre=2.5,
        parking_p=0.15,
        materials=(0.3, 0.5, 0.05, 0.15),
    ),
    "irregular_hills": StyleParams(  # irregular street layout, grassy hills
        modelled_on="Shanghai",
        block_x=(0, 0),
        block_y=(0, 0),
        street=(10, 16),
        lot=(16, 30),
        setback=(1, 3),
        height_p=(0.35, 0.42, 0.23),
        hmax=90,
        types=(0.4, 0.25, 0.15, 0.2),
        park_p=0.1,
        street_trees=0.5,
        lot_trees=1.0,
        irregular=True,
        hills=True,
    ),
}
"""The procedural outdoor styles, by name (in the order of :data:`OUTDOOR_STYLES`)."""

OUTDOOR_STYLES = tuple(STYLE_PARAMS)
INDOOR_STYLES = ("indoor", "indoor_office", "indoor_apartment", "indoor_hall", "indoor_warehouse")
"""Generated by :func:`sim.indoor.generate_indoor` (no parameters): the first floor plan and the four
layout families of :mod:`sim.indoor_layouts`."""
STYLES = OUTDOOR_STYLES + INDOOR_STYLES

TRAIN_STYLES = ("highrise_grid", "skyscraper_cluster", "lowrise_water")  # paper: New York, Las Vegas, Suzhou
TEST_STYLES = ("sprawl_blocks", "midrise_trees", "downtown_mixed")  # paper: San Francisco, Shenzhen, Chicago
VAL_STYLES = ("irregular_hills",)  # the remaining outdoor style (paper: Shanghai)

# Indoor split (sim/README.md): by generator and by seed. The four layout families train, validate and
# test on disjoint seeds (INDOOR_TEST_SEEDS are the test cities); the first floor plan ``indoor`` is held
# out: test only.
INDOOR_FAMILIES = ("indoor_office", "indoor_apartment", "indoor_warehouse", "indoor_hall")
INDOOR_TRAIN_STYLES = INDOOR_FAMILIES
INDOOR_VAL_STYLES = INDOOR_FAMILIES
INDOOR_TEST_STYLES = (*INDOOR_FAMILIES, "indoor")
INDOOR_TEST_SEEDS = range(9000, 10_000)
"""The indoor test cities: ``pipeline.navigate`` flies seeds 9000 + i (its ``CITY_SEED_BASE``). Training
and validation cities are ``vgf-sim dataset``'s derived 31-bit seeds per split and shard, none of them
in this range (checked by tests/sim/test_indoor.py for the datasets of sim/README.md)."""

if sorted(TRAIN_STYLES + VAL_STYLES + TEST_STYLES) != sorted(OUTDOOR_STYLES):
    raise ValueError("sim.styles: TRAIN/VAL/TEST_STYLES must partition the outdoor styles of STYLE_PARAMS")
if set(INDOOR_TRAIN_STYLES + INDOOR_VAL_STYLES + INDOOR_TEST_STYLES) != set(INDOOR_STYLES):
    raise ValueError("sim.styles: the indoor split must cover INDOOR_STYLES")
