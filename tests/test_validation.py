"""Every bad input of issue 14 is refused at the public edge by a ValueError subclass naming it.

One row per bad input: what is called, the error class, and a pattern the message must
match (the argument, polygon, vertex, parameter or config key it names).
"""

import math

import pytest
import torch
from hydra import compose, initialize_config_dir

import torchvertex as tv
from torchvertex.__main__ import CONFIG_DIR
from torchvertex.app import study_config
from torchvertex.config import SheetConfig, register_configs, torch_dtype
from torchvertex.errors import ConfigError, MeshError, ParameterError, TorchvertexError

NAN = math.nan
SQUARE = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
TYPES = ("outside", "patch")


def _mesh(vertices, polygons, **kw):
    return lambda: tv.Tissue.from_polygons(vertices, polygons, **kw)


def _pattern(**kw):
    return lambda: tv.Pattern.build(TYPES, **kw)


def _ramp(**values):
    return [{"pair": ("outside", "patch"), "t0": 0.0, "t1": 1.0, "start": 1.0, "end": 2.0, **values}]


def _energy_with(**params):
    def call():
        tissue = tv.hex_sheet(4, 4, batch_size=2, seed=[0, 1])
        return tv.energy_and_forces(tissue, tv.Params(**params))
    return call


def _stack_with_nan_tension():
    good = tv.Pattern.build(TYPES)
    sigma = good.sigma.clone()
    sigma[0, 0, 1] = sigma[0, 1, 0] = NAN
    bad = tv.Pattern(good.type_names, good.a, good.b, good.A0, sigma, good.boundary_sigma, good.c, good.noise)
    return tv.Pattern.stack([good, bad])


def _app(*overrides):
    def call():
        register_configs()
        with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
            cfg = compose("config", overrides=["tissue=tiny", *overrides])
        return study_config(cfg)
    return call


CASES = [
    # meshes (Tissue.from_polygons)
    ("duplicate polygon", _mesh(SQUARE, [[0, 1, 2], [0, 2, 3], [2, 1, 0]]), MeshError,
     r"polygon 2 duplicates polygon 0"),
    ("collinear polygon", _mesh([(0, 0), (1, 0), (2, 0)], [[0, 1, 2]]), MeshError, r"polygon 0 has zero area"),
    ("zero-area polygon in a mesh", _mesh([*SQUARE, (2.0, 0.0), (3.0, 0.0)], [[0, 1, 2, 3], [1, 4, 5]]), MeshError,
     r"polygon 1 has zero area"),
    ("coincident vertices", _mesh([(0, 0), (1, 0), (0, 1), (0, 1)], [[0, 1, 2], [1, 3, 2]]), MeshError,
     r"vertices 2 and 3 coincide"),
    ("near-coincident vertices", _mesh([(0, 0), (1, 0), (1 + 1e-13, 0), (0, 1)], [[0, 1, 2, 3]]), MeshError,
     r"vertices 1 and 2 of polygon 0 coincide"),
    ("fractional vertex index", _mesh(SQUARE, [[0, 1.5, 2], [0, 2, 3]]), MeshError,
     r"polygon 0 has a fractional vertex index 1\.5"),
    ("batch_size = 0", _mesh(SQUARE, [[0, 1, 2, 3]], batch_size=0), ConfigError, r"batch_size .*got 0"),
    ("batch_size = 0 (hex_sheet)", lambda: tv.hex_sheet(3, 3, batch_size=0), ConfigError, r"batch_size"),
    ("seed list of the wrong length", lambda: tv.hex_sheet(3, 3, batch_size=3, seed=[1, 2]), ConfigError,
     r"seed has 2 values, but batch_size = 3"),
    ("fractional seed", lambda: tv.hex_sheet(3, 3, seed=1.5), ConfigError, r"seed must be an integer"),
    ("float16 tissue", lambda: tv.hex_sheet(3, 3, dtype=torch.float16), ConfigError, r"dtype = torch\.float16"),
    ("bfloat16 tissue", lambda: tv.hex_sheet(3, 3, dtype=torch.bfloat16), ConfigError, r"dtype = torch\.bfloat16"),
    ("hex_sheet z_noise = nan", lambda: tv.hex_sheet(3, 3, z_noise=NAN), MeshError, r"z_noise .*nan"),
    ("hex_sheet patch_radius = nan", lambda: tv.hex_sheet(3, 3, patch_radius=NAN), MeshError, r"patch_radius"),
    # parameters
    ("a of the wrong shape", _energy_with(a=torch.ones(5)), ParameterError, r"parameter a has shape \(5,\)"),
    ("sigma of the wrong shape", _energy_with(sigma=torch.ones(3, 7)), ParameterError,
     r"parameter sigma has shape \(3, 7\)"),
    ("c with too many dimensions", _energy_with(c=torch.ones(2, 1, 1)), ParameterError, r"parameter c has shape"),
    ("Pattern.build bending nan", _pattern(bending={("outside", "patch"): NAN}), ParameterError,
     r"bending of type pair \('outside', 'patch'\) = nan"),
    ("Pattern.build default bending nan", _pattern(default_bending=NAN), ParameterError, r"bending .*= nan"),
    ("Pattern.build a nan", _pattern(cells={"patch": {"a": NAN}}), ParameterError, r"a of type 'patch' = nan"),
    ("Pattern.build noise nan", _pattern(noise={("outside", "patch"): NAN}), ParameterError,
     r"noise of type pair \('outside', 'patch'\) = nan"),
    ("Pattern.build tension nan", _pattern(tension={("outside", "patch"): NAN}), ParameterError,
     r"tension of type pair \('outside', 'patch'\) = nan"),
    ("Pattern.build boundary tension inf", _pattern(boundary_tension={"outside": math.inf}), ParameterError,
     r"boundary_tension of type 'outside' = inf"),
    ("Pattern.build ramp start nan", _pattern(ramps=_ramp(start=NAN)), ParameterError,
     r"ramp 0 \(outside\|patch\) start = nan"),
    ("Pattern.build ramp end nan", _pattern(ramps=_ramp(end=NAN)), ParameterError,
     r"ramp 0 \(outside\|patch\) end = nan"),
    ("Pattern.build ramp t1 nan", _pattern(ramps=_ramp(t1=NAN)), ParameterError, r"ramp 0 needs t1 > t0"),
    ("Pattern.stack a nan tension in tissue 1", _stack_with_nan_tension, ParameterError,
     r"tension of type pair \('outside', 'patch'\) = nan in tissue 1"),
    # configs
    ("tissue.z_noise = nan", lambda: SheetConfig(z_noise=NAN), ConfigError, r"tissue\.z_noise .*nan"),
    ("tissue.z_noise = nan (app)", _app("experiment.tissue.z_noise=nan"), ConfigError, r"tissue\.z_noise"),
    ("patch radius covering the sheet", lambda: SheetConfig(nx=6, ny=6, patch_radius=5.0), ConfigError,
     r"tissue\.patch_radius = 5\.0 makes every cell .* patch"),
    ("patch radius covering the sheet (app)", _app("experiment.tissue.patch_radius=50"), ConfigError,
     r"tissue\.patch_radius = 50"),
    ("dynamics.min_area < 0", lambda: tv.DynamicsConfig(min_area=-1e-3), ConfigError, r"dynamics\.min_area"),
    ("dynamics.min_area < 0 (app)", _app("experiment.dynamics.min_area=-1"), ConfigError, r"dynamics\.min_area"),
    ("dynamics.min_progress = 0", lambda: tv.DynamicsConfig(min_progress=0.0), ConfigError,
     r"dynamics\.min_progress"),
    ("experiment.dtype = float16", lambda: torch_dtype("float16"), ConfigError,
     r"experiment\.dtype = 'float16' is not supported"),
    ("experiment.dtype = float16 (app)", _app("experiment.dtype=float16"), ConfigError,
     r"experiment\.dtype = 'float16'"),
    ("experiment.dtype = bfloat16 (app)", _app("experiment.dtype=bfloat16"), ConfigError,
     r"experiment\.dtype = 'bfloat16'"),
]


@pytest.mark.parametrize("call, error, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_refused_by_name(call, error, message):
    with pytest.raises(error, match=message) as info:
        call()
    assert isinstance(info.value, TorchvertexError) and isinstance(info.value, ValueError)


def test_valid_neighbours_of_the_bad_inputs_are_accepted():
    """The checks refuse only what is wrong: integral float indices, one seed per tissue, a
    broadcasting parameter, float32 and a patch that leaves outside cells all pass."""
    tv.Tissue.from_polygons(SQUARE, [[0, 1.0, 2], [0, 2, 3]])
    tissue = tv.hex_sheet(4, 4, batch_size=2, seed=range(2), dtype=torch.float32, patch_radius=1.1)
    tv.energy_and_forces(tissue, tv.Params(sigma=torch.ones(2, 1, dtype=torch.float32)))
    assert SheetConfig(nx=6, ny=6, patch_radius=2.0).patch_radius == 2.0
    assert tv.DynamicsConfig(min_area=0.0).min_area == 0.0
    assert torch_dtype("float32") is torch.float32
