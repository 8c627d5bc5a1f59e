"""Spatial patterns of mechanics: cell types, per-type tables and tension modifiers.

A :class:`Pattern` turns a tissue's cell types (and, for active modifiers, its time and
geometry) into per-element :class:`Params` (docs/physics.md §4):

* cell parameters ``a, b, A0`` from per-type tables ``[B, T]``;
* an edge's tension from the pair of types it separates, ``sigma[B, T, T]`` (edges on
  the outer boundary of the sheet use ``boundary_sigma[B, T]`` of their one cell);
  bending ``c[B, T, T]`` likewise for interior edges;
* then, in this order: linear time ramps (:class:`Ramp`) and position-dependent profiles
  (:class:`MidlineProfile`) replace the tension of their type pair, and multiplicative
  noise scales it by ``1 + noise[B, T, T] * u`` with ``u`` uniform in [-1, 1] per edge,
  held in ``Tissue.edge_noise`` and redrawn when a T1 creates the edge;
* with a life cycle (:meth:`Pattern.with_life`, :mod:`torchvertex.growth`), each cell's
  ``A0`` grows from its value at birth and an apoptotic cell's ``A0`` falls to 0 while its
  ``b`` rises, read from the tissue's living state at every call.

Modifiers that depend on time or position are *active*: they are evaluated on detached
positions, so they exert no force through their derivative.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import torch

from . import rng
from .errors import ConfigError, ParameterError
from .geometry import cell_centroids, edge_midpoints
from .growth import GrowthConfig, LifeCycle
from .params import REFERENCE_A0, Params
from .tissue import Tissue, check_dtype, same_tables

Pair = tuple[str, str]


@dataclass(frozen=True)
class Ramp:
    """Tension of the edges between types ``pair`` goes linearly from ``start`` to ``end``
    over ``t0 <= t <= t1`` (constant before and after). Values are ``[B]`` tensors."""

    pair: tuple[int, int]
    t0: torch.Tensor
    t1: torch.Tensor
    start: torch.Tensor
    end: torch.Tensor

    def value(self, t: torch.Tensor) -> torch.Tensor:
        """``[B]`` tension at per-tissue times ``t``."""
        span = (self.t1 - self.t0).clamp_min(torch.finfo(t.dtype).tiny)
        s = ((t - self.t0) / span).clamp(0, 1)
        return self.start + (self.end - self.start) * s


@dataclass(frozen=True)
class MidlineProfile:
    """Tension ``T(φ) = base + amp · exp(−φ² / width)`` of the edges between types ``pair``.

    φ is the angle in degrees between the +y axis through ``centre`` (``[B, 2]``, the
    patch centre) and the line from the centre to the edge midpoint (in the xy-plane),
    in [0, 180]. ``base``, ``amp``, ``width`` are ``[B]`` tensors.
    """

    pair: tuple[int, int]
    centre: torch.Tensor
    base: torch.Tensor
    amp: torch.Tensor
    width: torch.Tensor

    def value(self, midpoints: torch.Tensor) -> torch.Tensor:
        """``[B, E]`` tension for edge midpoints ``[B, E, 3]``."""
        d = midpoints[..., :2] - self.centre.unsqueeze(1)
        phi = torch.rad2deg(torch.atan2(d[..., 0].abs(), d[..., 1]))
        return self.base.unsqueeze(1) + self.amp.unsqueeze(1) * torch.exp(-phi**2 / self.width.unsqueeze(1))


@dataclass(frozen=True)
class Pattern:
    """Per-type parameter tables for a batch of ``B`` tissues with ``T`` cell types."""

    type_names: tuple[str, ...]
    a: torch.Tensor
    b: torch.Tensor
    A0: torch.Tensor
    sigma: torch.Tensor
    boundary_sigma: torch.Tensor
    c: torch.Tensor
    noise: torch.Tensor
    ramps: tuple[Ramp, ...] = ()
    profiles: tuple[MidlineProfile, ...] = ()
    has_bending: bool | None = None
    #: growth, division and apoptosis (:meth:`with_life`); ``None``: cells neither grow nor die.
    life: LifeCycle | None = None
    #: :meth:`resolve` takes ``compile`` (:func:`~torchvertex.params.resolve_params`).
    compiles = True

    def __post_init__(self) -> None:
        if self.has_bending is None:  # decided once here, so resolve() needs no host sync
            object.__setattr__(self, "has_bending", bool((self.c != 0).any()))

    @property
    def batch_size(self) -> int:
        return self.a.shape[0]

    @property
    def quiet_after(self) -> torch.Tensor | None:
        """``[B]`` time after which no ramp changes the parameters (None without ramps);
        :func:`~torchvertex.simulate` declares no equilibrium before it."""
        if self.life is not None:  # growing cells never stop changing their targets
            return torch.full_like(self.a[:, 0], torch.inf)
        if not self.ramps:
            return None
        return torch.stack([r.t1 for r in self.ramps]).amax(0)

    def with_life(self, config: GrowthConfig | LifeCycle) -> Pattern:
        """This pattern with cells that grow, divide and die (:mod:`torchvertex.growth`): its
        :meth:`resolve` applies the growth and apoptosis modifiers; give ``pattern.life`` to
        the topology pass (``T1Pass(life=pattern.life)``) for the divisions.

        Raises:
            ConfigError: the config names a cell type the pattern lacks.
        """
        life = config if isinstance(config, LifeCycle) else LifeCycle.build(config, self.type_names, self.A0)
        if life.type_names != self.type_names:
            raise ConfigError(f"life cycle types {life.type_names} differ from the pattern's {self.type_names}")
        return dataclasses.replace(self, life=dataclasses.replace(life, A0=self.A0))

    # ---------------------------------------------------------- construction
    @staticmethod
    def build(
        type_names: Sequence[str],
        cells: Mapping[str, Mapping[str, float]] | None = None,
        tension: Mapping[Pair, float] | None = None,
        default_tension: float = 1.0,
        boundary_tension: Mapping[str, float] | None = None,
        bending: Mapping[Pair, float] | None = None,
        default_bending: float = 0.0,
        noise: Mapping[Pair, float] | None = None,
        ramps: Sequence[Mapping[str, object]] = (),
        profiles: Sequence[Mapping[str, object]] = (),
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> Pattern:
        """A pattern for one tissue (batch 1; combine with :meth:`stack`).

        Args:
            type_names: names of the cell types, in the order of ``Tissue.cell_type``.
            cells: ``{type: {"a": .., "b": .., "A0": ..}}``; missing values take the
                reference values a = 1, b = 0.1, A0 = 3√3/2.
            tension: ``{(type, type): σ}`` for edges between two types (either order);
                other pairs get ``default_tension``.
            boundary_tension: ``{type: σ}`` for outer-boundary edges of a cell of that
                type (default: the type's own ``(type, type)`` tension).
            bending: ``{(type, type): c}``, others ``default_bending``.
            noise: ``{(type, type): amplitude}`` of uniform multiplicative tension noise.
            ramps: ``[{"pair": (t1, t2), "t0": .., "t1": .., "start": .., "end": ..}]``.
            profiles: ``[{"pair": (t1, t2), "centre": (x, y), "base": 1.4, "amp": 2,
                "width": 200}]`` (:class:`MidlineProfile`).
        """
        names = tuple(type_names)
        n = len(names)
        if n == 0 or len(set(names)) != n:
            raise ConfigError(f"type_names must be distinct and non-empty, got {names}")
        index = {name: i for i, name in enumerate(names)}

        def type_index(name: str, where: str) -> int:
            if name not in index:
                raise ConfigError(f"unknown cell type {name!r} in {where}; known types: {names}")
            return index[name]

        def pair_index(pair: Sequence[str], where: str) -> tuple[int, int]:
            if len(pair) != 2:
                raise ConfigError(f"{where} needs a pair of cell types, got {pair!r}")
            return type_index(pair[0], where), type_index(pair[1], where)

        opts = dict(dtype=check_dtype(dtype), device=device)
        defaults = {"a": 1.0, "b": 0.1, "A0": REFERENCE_A0}
        tables = {k: torch.full((1, n), v, **opts) for k, v in defaults.items()}
        for name, values in (cells or {}).items():
            i = type_index(name, "cells")
            for key, v in values.items():
                if key not in tables:
                    raise ConfigError(f"unknown cell parameter {key!r} for type {name!r}; use a, b or A0")
                tables[key][0, i] = float(v)

        def pair_table(values: Mapping[Pair, float] | None, default: float, where: str) -> torch.Tensor:
            t = torch.full((1, n, n), float(default), **opts)
            for pair, v in (values or {}).items():
                i, j = pair_index(pair, where)
                t[0, i, j] = t[0, j, i] = float(v)
            return t

        sigma = pair_table(tension, default_tension, "tension")
        bsig = torch.diagonal(sigma, dim1=1, dim2=2).clone()
        for name, v in (boundary_tension or {}).items():
            bsig[0, type_index(name, "boundary_tension")] = float(v)
        c = pair_table(bending, default_bending, "bending")
        amp = pair_table(noise, 0.0, "noise")

        ramp_objs, prof_objs = _modifiers(ramps, profiles, pair_index, opts)
        return Pattern(names, tables["a"], tables["b"], tables["A0"], sigma, bsig, c, amp,
                       ramp_objs, prof_objs).validate()

    def validate(self) -> Pattern:
        """This pattern, after checking every value of every tissue (once, at construction).

        Raises:
            ParameterError: a non-finite value anywhere (tables, ramps, profiles), a
                negative ``a``, ``b``, ``A0``, bending or noise, or a noise amplitude above 1;
                the message names the parameter, the cell type or pair and the tissue.
        """
        names = self.type_names
        checks = [("a", self.a, True, "type"), ("b", self.b, True, "type"), ("A0", self.A0, True, "type"),
                  ("tension", self.sigma, False, "pair"), ("boundary_tension", self.boundary_sigma, False, "type"),
                  ("bending", self.c, True, "pair"), ("noise", self.noise, True, "pair")]
        for i, obj in enumerate(self.ramps):
            checks += [(f"ramp {i} ({_pair_name(names, obj.pair)}) {f}", getattr(obj, f), False, "")
                       for f in ("t0", "t1", "start", "end")]
        for i, obj in enumerate(self.profiles):
            checks += [(f"profile {i} ({_pair_name(names, obj.pair)}) {f}", getattr(obj, f), f == "width", "")
                       for f in ("centre", "base", "amp", "width")]
        for name, table, nonnegative, kind in checks:
            bad = ~torch.isfinite(table)
            if nonnegative:
                bad = bad | (table < 0)
            if name == "noise":
                bad = bad | (table > 1)
            if bool(bad.any()):
                where = torch.nonzero(bad)[0].tolist()
                element = f" of type {names[where[1]]!r}" if kind == "type" else \
                    f" of type pair ({names[where[1]]!r}, {names[where[2]]!r})" if kind == "pair" else ""
                rule = "must be finite" + (" and >= 0" if nonnegative else "") + \
                    (" and <= 1 (tensions keep their sign)" if name == "noise" else "")
                tissue = f" in tissue {where[0]} of the pattern" if self.batch_size > 1 else ""
                raise ParameterError(f"{name}{element} = {float(table[tuple(where)])}{tissue}; it {rule}")
        return self

    @staticmethod
    def stack(patterns: Sequence[Pattern]) -> Pattern:
        """Concatenate patterns of the same structure (types, ramps, profiles) along the batch.

        Raises:
            ConfigError: no pattern to stack, or patterns of different structures.
        """
        if len(patterns) == 0:
            raise ConfigError("Pattern.stack needs at least one pattern, got an empty sequence")
        ref = patterns[0]
        for p in patterns:
            if (p.type_names, len(p.ramps), len(p.profiles)) != (ref.type_names, len(ref.ramps), len(ref.profiles)):
                raise ConfigError("patterns to stack must have the same types, ramps and profiles")
            if [r.pair for r in p.ramps] != [r.pair for r in ref.ramps] or \
                    [q.pair for q in p.profiles] != [q.pair for q in ref.profiles]:
                raise ConfigError("patterns to stack must ramp and profile the same type pairs")

        def cat(objs: Sequence[object], cls: type) -> object:
            fields = {}
            for f in dataclasses.fields(cls):
                v = getattr(objs[0], f.name)
                fields[f.name] = torch.cat([getattr(o, f.name) for o in objs]) if isinstance(v, torch.Tensor) else v
            return cls(**fields)

        lives = [None if p.life is None else p.life.config for p in patterns]
        if any(c != lives[0] for c in lives):
            raise ConfigError("patterns to stack must share one growth config (or none)")
        out = dataclasses.replace(cat(patterns, Pattern), has_bending=any(p.has_bending for p in patterns))
        if ref.life is not None:
            out = dataclasses.replace(out, life=dataclasses.replace(ref.life, A0=out.A0))
        ramps = tuple(cat([p.ramps[i] for p in patterns], Ramp) for i in range(len(ref.ramps)))
        profiles = tuple(cat([p.profiles[i] for p in patterns], MidlineProfile) for i in range(len(ref.profiles)))
        return dataclasses.replace(out, ramps=ramps, profiles=profiles).validate()

    def select(self, index: torch.Tensor | Sequence[int]) -> Pattern:
        """The sub-batch ``index`` of a stacked pattern (tables, ramps and profiles); a
        batch-1 pattern is shared by every tissue and returned as it is."""
        if self.batch_size == 1:
            return self
        idx = torch.as_tensor(index, dtype=torch.long, device=self.a.device)

        def sub(obj: object) -> object:
            return dataclasses.replace(obj, **{f.name: getattr(obj, f.name)[idx] for f in dataclasses.fields(obj)
                                               if isinstance(getattr(obj, f.name), torch.Tensor)})

        out = dataclasses.replace(sub(self), ramps=tuple(sub(r) for r in self.ramps),
                                  profiles=tuple(sub(p) for p in self.profiles))
        return out if out.life is None else dataclasses.replace(out, life=dataclasses.replace(out.life, A0=out.A0))

    def expand(self, batch_size: int) -> Pattern:
        """This batch-1 pattern repeated for ``batch_size`` tissues."""
        if self.batch_size == batch_size:
            return self
        if self.batch_size != 1:
            raise ConfigError(f"cannot expand a pattern of batch {self.batch_size} to {batch_size}")
        return Pattern.stack([self] * batch_size)

    def with_centre_from(self, tissue: Tissue, cell_type: str) -> Pattern:
        """Set every profile's centre to the centroid (xy) of the cells of ``cell_type``
        (a batch-1 pattern is first expanded to the tissue's batch)."""
        if cell_type not in self.type_names:
            raise ConfigError(f"unknown cell type {cell_type!r}; known types: {self.type_names}")
        k = self.type_names.index(cell_type)
        sel = (tissue.cell_type == k).to(tissue.dtype)
        if not (sel.sum(1) > 0).all():
            raise ConfigError(f"some tissue has no cell of type {cell_type!r} to centre the profile on")
        cen = (cell_centroids(tissue)[..., :2] * sel.unsqueeze(-1)).sum(1) / sel.sum(1, keepdim=True)
        pattern = self.expand(tissue.batch_size)
        profiles = tuple(dataclasses.replace(p, centre=cen) for p in pattern.profiles)
        return dataclasses.replace(pattern, profiles=profiles)

    # ------------------------------------------------------------- evaluation
    def edge_types(self, tissue: Tissue) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Types of the cells on the two sides of each edge ``[B, E]`` (clamped) and the
        boundary flag ``[B, E]`` (true where one side is outside the sheet)."""
        return _edge_types(tissue.face, tissue.cell_type)

    def draw_noise(self, tissue: Tissue, mask: torch.Tensor | None = None) -> Tissue:
        """Redraw ``edge_noise`` (uniform in [-1, 1]) on the edges in ``mask`` ``[B, E]``
        (all edges when None) from each tissue's own random stream."""
        u = 2 * rng.uniform(tissue.seed, tissue.rng_counter, (tissue.n_edges,), tissue.dtype) - 1
        noise = u if mask is None else torch.where(mask, u, tissue.edge_noise)
        return tissue.replace(edge_noise=noise, rng_counter=tissue.rng_counter + 1)

    def _check(self, tissue: Tissue) -> None:
        if tissue.type_names != self.type_names:
            raise ConfigError(f"pattern types {self.type_names} differ from tissue types {tissue.type_names}")
        if self.batch_size not in (1, tissue.batch_size):
            raise ConfigError(f"pattern has batch {self.batch_size}, tissue has {tissue.batch_size}")

    def resolve(self, tissue: Tissue, compile: bool = False) -> Params:
        """Per-element :class:`Params` for the tissue's current types, times and positions.

        What depends on the topology, the cell types and the edge noise only is kept and
        used again while those tensors are the same objects, unmodified (a step without a
        topology change); the ramps (times) and profiles (positions) are applied on top at
        every call. ``compile``: that part, recomputed after every topology change, runs as
        one ``torch.compile``-d function (the same values: gathers, selections and one
        product; the batch dimension dynamic)."""
        key = (tissue.face, tissue.cell_type, tissue.edge_noise)
        hit = _RESOLVED.get("last")
        reuse = hit is not None and hit[0] is self and same_tables(hit[1], hit[2], key)
        fixed = hit[3] if reuse else self._fixed(tissue, compile)
        _RESOLVED["last"] = (self, key, tuple(t._version for t in key), fixed)
        if not (self.ramps or self.profiles or self.life is not None):
            return fixed["params"]
        return self._modulated(tissue, fixed)

    def _fixed(self, tissue: Tissue, compile: bool = False) -> dict:
        """The parts of :meth:`resolve` that do not change between topology changes."""
        self._check(tissue)
        args = (tissue.face, tissue.cell_type, tissue.edge_noise, self.a, self.b, self.A0, self.sigma,
                self.boundary_sigma, self.noise, self.c if self.has_bending else None)
        if compile:
            fn = _COMPILED.get("fixed")
            if fn is None:
                fn = _COMPILED["fixed"] = torch.compile(_fixed_tables, dynamic=None, options=COMPILE_OPTIONS)
            for v in args:
                if isinstance(v, torch.Tensor) and v.shape[0] == tissue.batch_size:
                    torch._dynamo.maybe_mark_dynamic(v, 0)
        else:
            fn = _fixed_tables
        out = fn(*args)
        params = Params.resolved(a=out.pop("a"), b=out.pop("b"), sigma=out.pop("tension"),
                                 A0=out.pop("A0"), c=out.pop("c") if self.has_bending else 0.0)
        return dict(out, params=params)

    def _modulated(self, tissue: Tissue, fixed: dict) -> Params:
        """:meth:`resolve` with ramps or profiles: their tensions on the fixed parts."""
        sigma, lo, hi, boundary = fixed["sigma"], fixed["lo"], fixed["hi"], fixed["boundary"]
        for ramp in self.ramps:
            i, j = sorted(ramp.pair)
            hit = (lo == i) & (hi == j) & ~boundary
            sigma = torch.where(hit, ramp.value(tissue.t).unsqueeze(1).expand_as(sigma), sigma)
        if self.profiles:
            mid = edge_midpoints(tissue, tissue.x.detach())
            for prof in self.profiles:
                i, j = sorted(prof.pair)
                hit = (lo == i) & (hi == j) & ~boundary
                sigma = torch.where(hit, prof.value(mid), sigma)
        p = fixed["params"]
        A0, b = (p.A0, p.b) if self.life is None else self.life.modify(tissue, p.A0, p.b)
        return Params.resolved(a=p.a, b=b, sigma=sigma * fixed["noise"], A0=A0, c=p.c)


_RESOLVED: dict[str, tuple] = {}
_COMPILED: dict[str, Callable] = {}

#: Inductor options of the compiled :func:`_fixed_tables`: a loop of table lookups
#: (indirect loads), which vectorised code gathers lane by lane, so no vectorisation (on
#: the budding job's batch vectorised code was no faster than eager; the job's
#: ``resolve_params`` is in ``benchmarks/bench_budding.py``'s profile, README).
COMPILE_OPTIONS: dict[str, object] = {"assert_indirect_indexing": False, "cpp.simdlen": 1}


def _edge_types(face: torch.Tensor, cell_type: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:meth:`Pattern.edge_types` from ``face [B, H]`` and ``cell_type [B, C]``."""
    faces = face.long().view(face.shape[0], -1, 2)
    t = cell_type.gather(1, faces.clamp_min(0).flatten(1)).view_as(faces)
    outside = faces < 0
    t0 = torch.where(outside[..., 0], t[..., 1], t[..., 0])
    t1 = torch.where(outside[..., 1], t[..., 0], t[..., 1])
    return t0, t1, outside.any(-1)


def _fixed_tables(face: torch.Tensor, cell_type: torch.Tensor, edge_noise: torch.Tensor, a: torch.Tensor,
                  b: torch.Tensor, A0: torch.Tensor, sigma: torch.Tensor, boundary_sigma: torch.Tensor,
                  noise: torch.Tensor, c: torch.Tensor | None) -> dict[str, torch.Tensor]:
    """:meth:`Pattern._fixed`'s tensors from the tissue's ``face [B, H]``, ``cell_type [B, C]``,
    ``edge_noise [B, E]`` and the pattern's tables (``[B or 1, T]``, ``[B or 1, T, T]``; ``c``
    None without bending): the cell parameters ``a, b, A0 [B, C]``, the edge tension before
    noise ``sigma``, the noise factor ``noise``, their product ``tension``, the sorted type pair
    ``lo, hi``, the boundary flag and ``c`` (zero on the boundary), all ``[B, E]``."""
    B, T = cell_type.shape[0], a.shape[-1]

    def cellwise(table: torch.Tensor) -> torch.Tensor:
        return table.expand(B, T).gather(1, cell_type)

    def pairwise(table: torch.Tensor) -> torch.Tensor:
        return table.expand(B, T, T).reshape(B, T * T).gather(1, flat)

    t0, t1, boundary = _edge_types(face, cell_type)
    flat = t0 * T + t1
    sig = torch.where(boundary, boundary_sigma.expand(B, T).gather(1, t0), pairwise(sigma))
    factor = 1 + pairwise(noise) * edge_noise
    out = {"a": cellwise(a), "b": cellwise(b), "A0": cellwise(A0), "sigma": sig, "noise": factor,
           "tension": sig * factor, "lo": torch.minimum(t0, t1), "hi": torch.maximum(t0, t1),
           "boundary": boundary}
    if c is not None:
        out["c"] = pairwise(c) * ~boundary
    return out

RAMP_KEYS = frozenset({"pair", "t0", "t1", "start", "end"})
PROFILE_KEYS = frozenset({"pair", "centre", "base", "amp", "width"})


def _modifiers(ramps: Sequence[Mapping[str, object]], profiles: Sequence[Mapping[str, object]],
               pair_index: Callable[[Sequence[str], str], tuple[int, int]], opts: dict
               ) -> tuple[tuple[Ramp, ...], tuple[MidlineProfile, ...]]:
    """The :class:`Ramp` and :class:`MidlineProfile` objects of :meth:`Pattern.build` (batch 1)."""

    def scalar(v: object) -> torch.Tensor:
        return torch.tensor([float(v)], **opts)

    ramp_objs = []
    for i, r in enumerate(ramps):
        r = dict(r)
        if set(r) != RAMP_KEYS:
            raise ConfigError(f"ramp {i} has keys {sorted(r)}; a ramp needs exactly {sorted(RAMP_KEYS)}")
        if not float(r["t1"]) > float(r["t0"]):
            raise ParameterError(f"ramp {i} needs t1 > t0, got t0={r['t0']}, t1={r['t1']}")
        ramp_objs.append(Ramp(pair_index(r["pair"], "ramps"), scalar(r["t0"]), scalar(r["t1"]),
                              scalar(r["start"]), scalar(r["end"])))
    prof_objs = []
    for p in profiles:
        p = dict(p)
        unknown = set(p) - PROFILE_KEYS
        if unknown:
            raise ConfigError(f"unknown profile keys {sorted(unknown)}")
        if not float(p.get("width", 200.0)) > 0:
            raise ParameterError("profile width must be positive")
        centre = torch.tensor([list(p.get("centre", (0.0, 0.0)))], **opts)
        prof_objs.append(MidlineProfile(pair_index(p["pair"], "profiles"), centre,
                                        scalar(p.get("base", 1.4)), scalar(p.get("amp", 2.0)),
                                        scalar(p.get("width", 200.0))))
    return tuple(ramp_objs), tuple(prof_objs)


def _pair_name(names: Sequence[str], pair: Sequence[int]) -> str:
    return f"{names[pair[0]]}|{names[pair[1]]}"


def uniform_pattern(type_names: Sequence[str] = ("cell",), a: float = 1.0, b: float = 0.1, sigma: float = 1.0,
                    A0: float = REFERENCE_A0, c: float = 0.0, **kw: object) -> Pattern:
    """The same parameters for every type (a convenience for tests and baselines)."""
    cells = {name: {"a": a, "b": b, "A0": A0} for name in type_names}
    return Pattern.build(type_names, cells=cells, default_tension=sigma, default_bending=c, **kw)


__all__ = ["MidlineProfile", "Pattern", "Ramp", "uniform_pattern"]
