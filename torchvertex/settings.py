"""Domain settings the studies share: the sheet, the topology pass and the float dtype.

They configure the core (:func:`torchvertex.hex_sheet`, :class:`torchvertex.topology.T1Pass`)
and live here, beside it, not in the app's :mod:`torchvertex.config`, which only registers
them with Hydra as the ``tissue`` and ``topology`` config groups.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from .errors import ConfigError


@dataclass(frozen=True)
class SheetConfig:
    """A hexagonal sheet with a central patch (the ``tissue`` config group; docs/physics.md §4).

    Attributes:
        nx, ny: columns and rows of hexagons.
        patch_radius: cells whose centres lie within this many cell spacings of the centre
            form the patch (3.1 gives 34 cells, 2.1 gives 14).
        z_noise: amplitude of the uniform initial z-perturbation of the free vertices.
        stretch: scale of the fixed boundary relative to the equilibrium size.
        max_sides: loop capacity per cell (T1s make cells with more sides).
    """

    nx: int = 20
    ny: int = 23
    patch_radius: float = 3.1
    z_noise: float = 0.1
    stretch: float = 1.0
    max_sides: int = 10

    def __post_init__(self) -> None:
        import math

        from .field_types import check_field_types
        from .tissue import patch_cells

        check_field_types(self, "tissue")
        if self.nx < 2 or self.ny < 2:
            raise ConfigError(f"tissue.nx and tissue.ny must be >= 2, got {self.nx} x {self.ny}")
        for name in ("patch_radius", "z_noise"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ConfigError(f"tissue.{name} must be finite and >= 0, got {getattr(self, name)}")
        if not 0 < self.stretch < math.inf:
            raise ConfigError(f"tissue.stretch must be finite and > 0, got {self.stretch}")
        if self.max_sides < 6:
            raise ConfigError(f"tissue.max_sides must be >= 6 (the hexagons), got {self.max_sides}")
        if patch_cells(self.nx, self.ny, self.patch_radius).all():
            raise ConfigError(f"tissue.patch_radius = {self.patch_radius} makes every cell of the {self.nx} x "
                              f"{self.ny} sheet patch; the cable needs outside cells around it")

    def build(self, seeds: Sequence[int], side: float | None = None, dtype: Any = None, device: Any = None) -> Any:
        """A batch of ``len(seeds)`` such sheets (:func:`torchvertex.hex_sheet`), one seed each."""
        import torch

        from .tissue import hex_sheet

        return hex_sheet(self.nx, self.ny, side=side, patch_radius=self.patch_radius, stretch=self.stretch,
                         z_noise=self.z_noise, batch_size=len(seeds), seed=list(seeds),
                         max_sides=self.max_sides, dtype=dtype or torch.float64, device=device)


@dataclass(frozen=True)
class PinchConfig:
    """Pinch-off and in-plane collapse detection (:class:`torchvertex.topology.PinchCriterion`).

    Attributes:
        enabled: detect them at all.
        neck_fraction: pinched when the ring is shorter than this fraction of the perimeter
            of a flat disc of the patch's area.
        min_ring_edges: ... or when at most this many ring edges are left.
        bud_aspect, one_side: a closed ring is a pinch-off only around a bud at least
            ``bud_aspect`` neck radii tall with an overhang across the neck plane of at most
            ``one_side`` of its height; otherwise it is ``closed_flat``.
        collapse_fraction: collapsed when the mean patch area falls below this fraction of
            A0 while the patch is flat (within ``flat_height``); 0 disables it.
        every: test every this many steps.
    The rules: :mod:`torchvertex.outcomes`.
    """

    enabled: bool = True
    neck_fraction: float = 0.1
    min_ring_edges: int = 2
    bud_aspect: float = 2.0
    one_side: float = 0.25
    collapse_fraction: float = 0.1
    flat_height: float = 0.05
    every: int = 10


#: The junction policies of :attr:`TopologyConfig.junctions`.
JUNCTION_POLICIES = ("paper", "resolve", "energy")


@dataclass(frozen=True)
class TopologyConfig:
    """T1 policy and threshold (the ``topology`` config group; :class:`torchvertex.topology.T1Pass`).

    Attributes:
        junctions: how short junctions are resolved: ``paper`` (default: ``policy`` below,
            the paper's rule: intercalate at threshold, with the stochastic resolution of
            stubborn junctions), ``resolve`` (every short edge merges into a many-fold
            vertex, which splits by force, :mod:`torchvertex.topology.junctions`; ``policy``,
            the stochastic settings and ``energy_rule`` are then not used) or ``energy``
            (``policy`` with the energy rule: a T1 kept only if it does not raise the energy).
        policy: ``intercalate``, ``merge`` or ``stochastic`` (noisy resolution of stubborn
            junctions, which breaks T1 storms on the cable).
        threshold: a fixed T1 length, or ``None`` for ``threshold_factor · |σ| · η · Δt``.
        threshold_factor: the 2 of ``2 σ η Δt``.
        min_threshold: a floor under ``2 σ η Δt`` (0: none); it stops T1 storms from
            driving the step and the edge lengths down together.
        new_length_factor: new edge length over the old one.
        window_steps, flip_probability, max_angle, length_spread: the stochastic
            resolution (:class:`torchvertex.topology.StochasticResolution`).
        merge_after: a stubborn junction that has made this many attempts is kept as a
            four-fold vertex instead of being resolved again (``null``: never), which ends
            its flip-flopping (:class:`torchvertex.topology.StochasticResolution`).
        max_events: T1 candidate slots per tissue and step (events that share a cell wait
            a step).
        t2_area: extrude a three-sided cell below this fraction of its A0 (or with all
            three edges below the T1 threshold); ``null``: no T2 (:mod:`torchvertex.extrusion`).
        energy_rule: keep a T1 only if it does not raise the energy against the unflipped
            edge rescaled to the same length (VertAX's rule against flip-flopping junctions;
            :mod:`torchvertex.flipcheck`).
        pinch: pinch-off / collapse detection.
        compile: run the pass's detection, T1 kernel, T2 candidates and pinch measures
            ``torch.compile``-d (``T1Pass(compile=...)``,
            :mod:`torchvertex.topology.compiled`); ``null`` (default): as the study's
            ``dynamics.compile`` (the ``compile`` argument of :meth:`build`).
    """

    junctions: str = "paper"
    policy: str = "stochastic"
    threshold: float | None = None
    threshold_factor: float = 2.0
    min_threshold: float = 0.0
    new_length_factor: float = 2.2
    window_steps: float = 20.0
    flip_probability: float = 0.5
    max_angle: float = 30.0
    length_spread: float = 1.0
    merge_after: int | None = None
    max_events: int = 8
    t2_area: float | None = None
    energy_rule: bool = False
    pinch: PinchConfig = field(default_factory=PinchConfig)
    compile: bool | None = None

    def __post_init__(self) -> None:
        if self.junctions not in JUNCTION_POLICIES:
            raise ConfigError(f"topology.junctions = {self.junctions!r}; choose one of {JUNCTION_POLICIES}")
        if self.junctions == "resolve":  # settings of the paper's rule would go unused: say so
            unused = [f"{k} = {v!r}" for k, v, default in (("policy", self.policy, "stochastic"),
                                                          ("energy_rule", self.energy_rule, False),
                                                          ("merge_after", self.merge_after, None)) if v != default]
            if unused:
                raise ConfigError(f"topology.{', topology.'.join(unused)} applies only to the paper's rule, and "
                                  "topology.junctions = 'resolve' (merge, then split by force) does not use it; "
                                  "set topology.junctions=paper (or energy) to use it")

    def build(self, mobility: float = 1.0, pattern: Any = None, patch: str = "patch", compile: bool = False) -> Any:
        """The :class:`torchvertex.topology.T1Pass` these settings describe (``compile``: its
        ``compile`` where :attr:`compile` is ``None``)."""
        from .topology import PinchCriterion, StochasticResolution, T1Pass

        rules = {k: v for k, v in dataclasses.asdict(self.pinch).items() if k != "enabled"}
        pinch = PinchCriterion(patch=patch, **rules) if self.pinch.enabled else None
        stochastic = StochasticResolution(window_steps=self.window_steps, flip_probability=self.flip_probability,
                                          max_angle=self.max_angle, length_spread=self.length_spread,
                                          merge_after=self.merge_after)
        policy = "resolve" if self.junctions == "resolve" else self.policy
        energy_rule = self.junctions == "energy" or (self.energy_rule and self.junctions == "paper")
        return T1Pass(policy, threshold=self.threshold, mobility=mobility,
                      threshold_factor=self.threshold_factor, min_threshold=self.min_threshold,
                      new_length_factor=self.new_length_factor,
                      stochastic=stochastic, pattern=pattern, pinch=pinch, t2_area=self.t2_area,
                      energy_rule=energy_rule, max_events=self.max_events,
                      compile=compile if self.compile is None else self.compile)


def torch_dtype(name: str, key: str = "experiment.dtype") -> Any:
    """The torch floating dtype called ``name``: ``float64`` or ``float32`` only.

    Raises:
        ConfigError: any other name (``float16``, ``bfloat16``, ``int32``, a typo), naming ``key``.
    """
    import torch

    from .tissue import SUPPORTED_DTYPES

    dtype = getattr(torch, str(name), None)
    if dtype not in SUPPORTED_DTYPES:
        raise ConfigError(f"{key} = {name!r} is not supported; use float64 or float32 "
                          "(float16 and bfloat16 are too coarse for the vertex model)")
    return dtype


__all__ = ["PinchConfig", "SheetConfig", "TopologyConfig", "torch_dtype"]
