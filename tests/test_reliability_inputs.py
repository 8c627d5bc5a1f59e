"""The inputs of issue 32 (item 6) are refused at construction, by name.

One row per bad input: what is called, the error class (a ``torchvertex.errors`` class,
so a ``ValueError``) and a pattern the message must match (the polygon, argument, config
key or size it names, and the problem). Families: self-intersecting or folded cells,
non-integer sizes, seeds outside the generator's range, config fields of the wrong type,
coincidence in the target dtype, batches beyond memory, and empty stacks.
"""

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

import torchvertex as tv
from torchvertex import rng
from torchvertex.__main__ import CONFIG_DIR
from torchvertex.app import study_config
from torchvertex.config import register_configs
from torchvertex.errors import ConfigError, MeshError, TorchvertexError
from torchvertex.settings import SheetConfig, TopologyConfig
from torchvertex.studies import appendage, buckling, budding, intercalation

#: A pentagon whose edges 0-1 and 3-4 cross (non-zero vector area, so not caught as flat).
CROSSED = [(0, 0), (3, 0), (3, 1), (1, 1), (1, -1)]
#: Vertex 3 lies on the edge 0-1 of its own polygon (touches it).
TOUCHING = [(0, 0), (2, 0), (2, 2), (1, 0), (0, 2)]
#: A square offset to y = 1 with an extra vertex 3e-8 above vertex 1: distinct in float64,
#: the same point in float32.
FINE = [(0, 1), (1, 1), (1, 1 + 3e-8), (1, 2), (0, 2)]
STAR = np.c_[np.cos(np.deg2rad(90 + 144 * np.arange(5))), np.sin(np.deg2rad(90 + 144 * np.arange(5)))]
BIG = 10**9


def _mesh(vertices, polygons, **kw):
    return lambda: tv.Tissue.from_polygons(vertices, polygons, **kw)


def _app(*overrides):
    def call():
        register_configs()
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            cfg = compose("config", overrides=list(overrides))
        return study_config(cfg)
    return call


SEED_RANGE = r"must be an integer in \[0, 2\^32\), the generator's range"

CASES = [
    # self-intersecting, non-simple and folded cells
    ("crossed pentagon", _mesh(CROSSED, [[0, 1, 2, 3, 4]]), MeshError,
     r"polygon 0 is not simple: its edges 0-1 and 3-4 cross"),
    ("pentagram", _mesh(STAR, [[0, 1, 2, 3, 4]]), MeshError, r"polygon 0 is not simple"),
    ("vertex on a non-adjacent edge", _mesh(TOUCHING, [[0, 1, 2, 3, 4]]), MeshError,
     r"polygon 0 is not simple: its edges 0-1 and 2-3 cross or touch"),
    ("crossed pentagon in 3D", _mesh([(0, 0, 0), (3, 0, 0), (3, 1, 0.3), (1, 1, 0.3), (1, -1, 0)], [[0, 1, 2, 3, 4]]),
     MeshError, r"polygon 0 is not simple"),
    ("crossed cell in a sheet", _mesh([*CROSSED, (0, -2), (3, -2)], [[5, 6, 1, 0], [0, 1, 2, 3, 4]]), MeshError,
     r"polygon 1 is not simple"),
    ("symmetric bow tie", _mesh([(0, 0), (1, 1), (1, 0), (0, 1)], [[0, 1, 2, 3]]), MeshError,
     r"polygon 0 has zero area .*crosses itself"),
    ("cell folded over its neighbour", _mesh([(0, 0), (1, 0), (0.5, 1), (0.5, 0.5)], [[0, 1, 2], [0, 1, 3]]),
     MeshError, r"cell 1 is folded over its neighbours"),
    # non-integer sizes
    ("hex_sheet nx = 3.5", lambda: tv.hex_sheet(3.5, 3), MeshError, r"nx must be an integer, got 3\.5 \(float\)"),
    ("hex_sheet ny = '4'", lambda: tv.hex_sheet(3, "4"), MeshError, r"ny must be an integer, got '4' \(str\)"),
    ("hex_sheet nx = True", lambda: tv.hex_sheet(True, 3), MeshError, r"nx must be an integer, got True"),
    ("hex_sheet nx = 4.0", lambda: tv.hex_sheet(4.0, 3), MeshError, r"nx must be an integer, got 4\.0"),
    ("hex_sheet max_sides = 10.5", lambda: tv.hex_sheet(3, 3, max_sides=10.5), MeshError,
     r"max_sides must be an integer, got 10\.5"),
    ("hex_sheet side = '1'", lambda: tv.hex_sheet(3, 3, side="1"), MeshError, r"side must be a number, got '1'"),
    ("hex_sheet stretch = None", lambda: tv.hex_sheet(3, 3, stretch=None), MeshError, r"stretch must be a number"),
    ("hexagon_polygons nx = 2.5", lambda: tv.tissue.hexagon_polygons(2.5, 2, 1.0), MeshError,
     r"nx must be an integer"),
    ("tissue.nx = 3.5", lambda: SheetConfig(nx=3.5), ConfigError, r"tissue\.nx must be an integer, got 3\.5"),
    ("tissue.ny = '4'", lambda: SheetConfig(ny="4"), ConfigError, r"tissue\.ny must be an integer, got '4'"),
    ("budding n_seeds = 2.5", lambda: budding.Config(n_seeds=2.5), ConfigError,
     r"experiment\.n_seeds must be an integer, got 2\.5"),
    ("appendage replicas = '3'", lambda: appendage.Config(replicas="3"), ConfigError,
     r"experiment\.replicas must be an integer, got '3'"),
    ("intercalation nx = 16.0", lambda: intercalation.Config(nx=16.0), ConfigError,
     r"experiment\.nx must be an integer, got 16\.0"),
    # seeds outside the generator's range
    ("seed = 2^64", lambda: tv.hex_sheet(3, 3, seed=2**64), ConfigError, "seed " + SEED_RANGE),
    ("seed = 2^32", lambda: tv.hex_sheet(3, 3, seed=2**32), ConfigError, "seed " + SEED_RANGE),
    ("seed = -1", lambda: tv.hex_sheet(3, 3, seed=-1), ConfigError, "seed " + SEED_RANGE + r".*got -1"),
    ("numpy uint64 seed 2^63", lambda: tv.hex_sheet(3, 3, seed=np.uint64(2**63)), ConfigError, "seed " + SEED_RANGE),
    ("one seed of a batch out of range", lambda: tv.hex_sheet(3, 3, batch_size=2, seed=[0, 2**40]), ConfigError,
     r"seed\[1\] " + SEED_RANGE),
    ("seed tensor out of range", _mesh([(0, 0), (1, 0), (0, 1)], [[0, 1, 2]], batch_size=2,
                                       seed=torch.tensor([1, -5])), ConfigError, r"seed\[1\] " + SEED_RANGE),
    ("budding seed = 2^32", lambda: budding.Config(seed=2**32), ConfigError, r"experiment\.seed " + SEED_RANGE),
    ("budding seeds run past 2^32", lambda: budding.Config(seed=2**32 - 1, n_seeds=2), ConfigError,
     r"experiment\.seed \+ n_seeds - 1 \(the last seed\) " + SEED_RANGE),
    ("budding seed list item", lambda: budding.Config(seed=(1, 2**33)), ConfigError,
     r"experiment\.seed\[1\] " + SEED_RANGE),
    ("appendage replicas run past 2^32", lambda: appendage.Config(seed=2**32 - 3), ConfigError,
     r"experiment\.seed \+ replicas - 1 .*" + SEED_RANGE),
    ("intercalation seed = 2^40", lambda: intercalation.Config(seed=2**40), ConfigError,
     r"experiment\.seed " + SEED_RANGE),
    ("cable buckling seed = -2", lambda: buckling.CableConfig(seed=-2), ConfigError,
     r"experiment\.seed " + SEED_RANGE),
    ("seed = 2^64 (app)", _app("experiment.seed=18446744073709551616"), ConfigError,
     r"experiment\.seed " + SEED_RANGE),
    ("seed = 2^32 (app, intercalation)", _app("experiment=intercalation", "experiment.seed=4294967296"), ConfigError,
     r"experiment\.seed " + SEED_RANGE),
    # config field types, at construction
    ("dynamics.dt0 = '0.1'", lambda: tv.DynamicsConfig(dt0="0.1"), ConfigError,
     r"dynamics\.dt0 must be a number or None, got '0\.1' \(str\)"),
    ("dynamics.check_every = 2.5", lambda: tv.DynamicsConfig(check_every=2.5), ConfigError,
     r"dynamics\.check_every must be an integer, got 2\.5"),
    ("dynamics.compile = 'yes'", lambda: tv.DynamicsConfig(compile="yes"), ConfigError,
     r"dynamics\.compile must be true or false or None"),
    ("nested topology.max_events = '8'", lambda: budding.Config(topology=TopologyConfig(max_events="8")),
     ConfigError, r"experiment\.topology\.max_events must be an integer, got '8'"),
    ("budding compare_2d = 'no'", lambda: budding.Config(compare_2d="no"), ConfigError,
     r"experiment\.compare_2d must be true or false"),
    ("budding dtype = 64", lambda: budding.Config(dtype=64), ConfigError, r"experiment\.dtype must be a string"),
    ("budding tissue given as a dict", lambda: budding.Config(tissue={"nx": 4}), ConfigError,
     r"experiment\.tissue must be a SheetConfig"),
    ("intercalation high = '3'", lambda: intercalation.Config(high="3"), ConfigError,
     r"experiment\.high must be a number, got '3'"),
    ("cable buckling T_values of strings", lambda: buckling.CableConfig(T_values=("a", "b")), ConfigError,
     r"experiment\.T_values must be a list of numbers"),
    ("appendage dynamics.max_steps = 1e3", lambda: appendage.Config(dynamics=_dynamics_with_max_steps()), ConfigError,
     r"experiment\.dynamics\.max_steps must be an integer, got 1000\.0"),
    # coincidence in the target dtype
    ("vertices coincide in float32", _mesh(FINE, [[0, 1, 2, 3, 4]], dtype=torch.float32), MeshError,
     r"vertices 1 and 2 coincide at \[1\.0, 1\.0, 0\.0\] in float32"),
    ("vertices nearly coincide in float32", _mesh([(0, 0), (1, 0), (1, 1e-6), (1, 1), (0, 1)], [[0, 1, 2, 3, 4]],
                                                  dtype=torch.float32), MeshError,
     r"vertices 1 and 2 of polygon 0 coincide in float32"),
    ("vertex beyond float32's range", _mesh([(0, 0), (1, 0), (1, 1e40)], [[0, 1, 2]], dtype=torch.float32),
     MeshError, r"vertex 2 has a coordinate .* beyond the range of torch\.float32"),
    ("cast to float32 joins two vertices", lambda: tv.Tissue.from_polygons(FINE, [[0, 1, 2, 3, 4]]).to(
        dtype=torch.float32), MeshError, r"tissue 0: vertices 1 and 2 \(edge \d+\) coincide in float32"),
    ("cast to float16", lambda: tv.hex_sheet(3, 3).to(dtype=torch.float16), ConfigError, r"dtype = torch\.float16"),
    # batches beyond memory, refused before allocating
    ("hex_sheet batch_size = 10^9", lambda: tv.hex_sheet(20, 23, batch_size=BIG), ConfigError,
     r"batch_size = 1000000000: the tissues need about [\d.]+ TB .*\(1\d\d kB each\), more than the .* free on cpu"),
    ("budding n_seeds = 10^9", lambda: budding.Config(n_seeds=BIG), ConfigError,
     r"experiment: \d+ runs \(n_seeds = 1000000000 per point\) need about [\d.e+]+ GB of host memory"),
    ("budding n_seeds = 10^9, queued", lambda: budding.Config(n_seeds=BIG, batch_size=64), ConfigError,
     r"experiment: 6000000000 runs .*\(256 B per run for the ensemble table and a batch of 64 tissues"),
    ("appendage replicas = 10^9", lambda: appendage.Config(replicas=BIG), ConfigError,
     r"experiment\.replicas x len\(cable_amp\) = 1000000000: the tissues need about"),
    ("budding n_seeds = 10^9 (app)", _app("experiment.n_seeds=1000000000"), ConfigError,
     r"n_seeds = 1000000000 per point"),
    # empty stacks
    ("Pattern.stack([])", lambda: tv.Pattern.stack([]), ConfigError, r"Pattern\.stack needs at least one pattern"),
    ("Tissue.stack([])", lambda: tv.Tissue.stack([]), MeshError, r"stack needs at least one tissue"),
]


def _dynamics_with_max_steps():
    # a DynamicsConfig built around its own check (as a Hydra node converted by hand might be)
    cfg = tv.DynamicsConfig()
    object.__setattr__(cfg, "max_steps", 1000.0)
    return cfg


@pytest.mark.parametrize("call, error, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_refused_at_construction_by_name(call, error, message):
    with pytest.raises(error, match=message) as info:
        call()
    assert isinstance(info.value, TorchvertexError) and isinstance(info.value, ValueError)


def test_seeds_outside_the_range_would_repeat_streams():
    """Why the range is [0, 2^32): the hash reads 32 bits, so s and s + 2^32 draw alike."""
    u = rng.uniform(torch.tensor([7, 7 + rng.SEED_LIMIT]), torch.zeros(2, dtype=torch.long), (5,), torch.float64)
    assert torch.equal(u[0], u[1])


def test_valid_neighbours_are_accepted():
    """The checks refuse only what is wrong: concave, 3D and curved cells, collinear
    vertices on a side, numpy sizes and seeds at the ends of the range, ints for floats
    and lists for tuples in configs, float32 sheets and casts all pass."""
    tv.Tissue.from_polygons([(0, 0), (2, 0), (2, 2), (1, 0.5), (0, 2)], [[0, 1, 2, 3, 4]])  # concave
    tv.Tissue.from_polygons([(0, 0), (1, 0), (2, 0), (2, 1), (0, 1)], [[0, 1, 2, 3, 4]])  # a vertex on a side
    tv.Tissue.from_polygons([(0, 0, 0), (1, 0, 0), (1, 1, 1), (0, 1, 1)], [[0, 1, 2, 3]])  # tilted
    box = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
    tv.Tissue.from_polygons(box, [[0, 1, 2, 3], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])  # open box
    curved = tv.hex_sheet(5, 5, z_noise=0.2)
    tv.Tissue.from_polygons(curved.x[0], curved.polygons(0))
    tv.hex_sheet(np.int64(4), 4, batch_size=np.int32(2), seed=[0, np.uint32(rng.SEED_LIMIT - 1)],
                 dtype=torch.float32, max_sides=np.int64(12))
    assert tv.hex_sheet(4, 4, stretch=1, side=1).to(dtype=torch.float32).dtype == torch.float32
    tv.Tissue.from_polygons(FINE, [[0, 1, 2, 3, 4]])  # fine in float64
    assert budding.Config(T=[3, 4], seed=[0, rng.SEED_LIMIT - 1], n_seeds=10**5, batch_size=8).T == (3.0, 4.0)
    assert tv.DynamicsConfig(dt0=1, t_max=5).dt0 == 1
    assert SheetConfig(nx=np.int64(6), ny=6).nx == 6
    assert len(tv.Pattern.stack([tv.Pattern.build(("a",))]).type_names) == 1
