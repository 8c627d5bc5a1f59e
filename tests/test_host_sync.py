"""No host synchronisation in the budding step loop between two checks (issue 30, item 6).

On an accelerator, an op whose result the host must read (a tensor turned into a Python
number or bool, a data-dependent output shape, a copy to or from host memory) waits for
every kernel queued before it; one such op per step stalls the queue at every step. The
runner reads the batch at its checks only (every ``dynamics.check_every`` steps, the
status, rows and events of :func:`torchvertex.runner._loop`), so the steps between two
checks must queue work without waiting.

No accelerator is needed to see this. The run goes on a *stand-in accelerator*: every
tensor is a CPU tensor wrapped in a subclass that reports the ``meta`` device (a device
that is not the CPU, so every ``device.type == "cpu"`` shortcut of the code is off, as on
a GPU), and a :class:`~torch.utils._python_dispatch.TorchDispatchMode` computes each op on
the wrapped CPU tensors and records the ones that would sync on a real device:

* ``aten._local_scalar_dense`` (``.item()``, ``bool()``, ``int()``, ``float()`` of a
  tensor, a tensor in an ``if``), ``aten.is_nonzero``, ``aten.equal`` (``torch.equal``
  returns a Python bool);
* ops whose output shape depends on the values: ``aten.nonzero``, ``aten.masked_select``,
  indexing with a boolean mask (``aten.index`` with a bool index, ``aten.index_put`` with
  a bool mask), ``aten.unique*``, ``aten.repeat_interleave`` without ``output_size``;
* copies to the host: a ``_to_copy``/``copy_`` from a device tensor to the CPU
  (``.cpu()``, ``.to("cpu")``), ``.tolist()``, ``.numpy()``;
* copies from the host: ``torch.tensor``/``torch.as_tensor`` of Python data onto the
  device and a CPU tensor copied to it (a ``non_blocking=False`` copy from pageable memory
  waits for the stream), and a CPU tensor of one or more dimensions used with device
  tensors in one op (an error on a real device; 0-d CPU tensors are scalars, allowed).

What it cannot see: a host read that bypasses the dispatcher other than the ones above
(e.g. ``untyped_storage().data_ptr()`` on the device, which would raise here), and the
compiled paths (the window is eager, ``dynamics.compile = False``).

The state is built as the runner builds it (:func:`torchvertex.studies.budding.ensemble_of`,
:meth:`RunState.start`, :func:`torchvertex.dynamics.integrate` up to the first check, the
event log taken there as the runner's check does), on the tiny sheet of
``conf/experiment/budding.yaml`` (10 x 11, patch radius 2.1) with the study's step and a check
every 50 steps (the committed diagram's), a cable tension that makes T1s in the window
(T = 8, f = 0.5: 4 to 7 per tissue) and a batch of 4. The topology pass runs its GPU path
(``skip_idle=False``: its fixed-shape kernel at every step, no host-side test of whether any
edge is short; the stand-in device would choose that by itself, it is set explicitly so a
change of the default cannot empty the window). The window is the steps between the first
check and the next one, ``integrate(state, ..., until=step + check_every)``; it holds a
pinch-off test (every 10 steps), records of the time series and T1s.

The event log's flush (every ``topology.flush_every`` calls of the pass, its one host sync,
``int(count)`` and a copy of the buffer) is allowed at checks only: the runner takes the log
at each check (``take_events`` flushes it), and with the default ``flush_every =
check_every`` the flush falls on the last step before a check. Here ``flush_every`` is set
above the window, so that no flush falls inside it and the count is of the step loop alone.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import sys
import traceback
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from torchvertex.dynamics import RunState, integrate
from torchvertex.settings import SheetConfig
from torchvertex.studies import budding
from torchvertex.tissue import RUNNING

#: The device the stand-in accelerator's tensors report: not the CPU, and constructible
#: without any accelerator.
DEVICE = torch.device("meta")

aten = torch.ops.aten

#: Ops that return a host value or a value-dependent shape (always a sync).
_SYNC_OPS = frozenset({
    aten._local_scalar_dense, aten.is_nonzero, aten.equal, aten.nonzero, aten.masked_select, aten._unique,
    aten._unique2, aten.unique_dim, aten.unique_consecutive, aten.unique_dim_consecutive,
})
_INDEX_OPS = frozenset({aten.index, aten.index_put, aten.index_put_, aten._index_put_impl_})
_COPY_OPS = frozenset({aten._to_copy, aten.copy_, aten.copy})


@dataclasses.dataclass(frozen=True)
class Sync:
    """One recorded host synchronisation: what (``op``), of which kind, and from where
    (the innermost torchvertex frames, ``file:line function``)."""

    kind: str
    op: str
    where: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.kind}: {self.op} at " + " <- ".join(self.where or ("(outside torchvertex)",))


def _where(depth: int = 4) -> tuple[str, ...]:
    """The innermost ``depth`` frames of the stack that lie in the torchvertex package."""
    frames = [f for f in traceback.extract_stack() if "/torchvertex/" in f.filename.replace("\\", "/")]
    return tuple(f"{f.filename.replace(chr(92), '/').split('/torchvertex/')[-1]}:{f.lineno} {f.name}"
                 for f in reversed(frames[-depth:]))


class OnDevice(torch.Tensor):
    """A CPU tensor (``inner``) that reports :data:`DEVICE`: the stand-in accelerator's
    tensors. Its ops run only under :class:`StandInAccelerator`."""

    inner: torch.Tensor
    recorder: StandInAccelerator | None = None

    @staticmethod
    def __new__(cls, inner: torch.Tensor) -> OnDevice:
        out = torch.Tensor._make_wrapper_subclass(cls, inner.shape, strides=inner.stride(),
                                                  storage_offset=inner.storage_offset(), dtype=inner.dtype,
                                                  device=DEVICE, requires_grad=inner.requires_grad)
        out.inner = inner
        return out

    def __repr__(self) -> str:
        return f"OnDevice({self.inner!r})"

    def tolist(self) -> Any:
        """The values as Python lists (recorded: a copy to the host)."""
        self._record("to host", "Tensor.tolist")
        return self.inner.tolist()

    def numpy(self, *, force: bool = False) -> Any:
        """The values as a numpy array (recorded: a copy to the host)."""
        self._record("to host", "Tensor.numpy")
        return self.inner.numpy()

    def _record(self, kind: str, op: str) -> None:
        if OnDevice.recorder is not None:
            OnDevice.recorder.record(kind, op)

    @classmethod
    def __torch_dispatch__(cls, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        raise RuntimeError(f"{func} on a stand-in accelerator tensor outside StandInAccelerator")


def _is_device(device: Any) -> bool:
    return device is not None and torch.device(device) == DEVICE


class StandInAccelerator(TorchDispatchMode):
    """Runs every op on the CPU tensors inside :class:`OnDevice` wrappers and, while
    :attr:`recording`, records the ops that would sync a real device (module docstring)."""

    def __init__(self) -> None:
        super().__init__()
        self.recording = False
        self.syncs: list[Sync] = []

    def record(self, kind: str, op: str) -> None:
        if self.recording:
            self.syncs.append(Sync(kind, op, _where()))

    def __torch_dispatch__(self, func: Any, types: Any, args: tuple = (), kwargs: dict | None = None) -> Any:
        kwargs = dict(kwargs or {})
        device = kwargs.get("device")
        to_host = device is not None and torch.device(device).type == "cpu"
        to_device = _is_device(device)
        if to_device:
            kwargs["device"] = torch.device("cpu")
        wrapped: dict[int, OnDevice] = {}
        host: list[torch.Tensor] = []

        def unwrap(a: Any) -> Any:
            if isinstance(a, OnDevice):
                wrapped[id(a.inner)] = a
                return a.inner
            if isinstance(a, torch.Tensor):
                host.append(a)
            elif isinstance(a, list | tuple):
                return type(a)(unwrap(b) for b in a)
            return a

        args = tuple(unwrap(a) for a in args)
        kwargs = {k: unwrap(v) for k, v in kwargs.items()}
        if self.recording:
            self._classify(func, args, kwargs, bool(wrapped), host, to_host, to_device)
        out = func(*args, **kwargs)
        if to_host or not (wrapped or to_device):
            return out

        def wrap(o: Any) -> Any:
            if isinstance(o, torch.Tensor) and not isinstance(o, OnDevice):
                w = wrapped.get(id(o))
                return OnDevice(o) if w is None else w
            if isinstance(o, list | tuple):
                return type(o)(wrap(b) for b in o)
            return o

        return wrap(out)

    def _classify(self, func: Any, args: tuple, kwargs: dict, on_device: bool, host: list[torch.Tensor],
                  to_host: bool, to_device: bool) -> None:
        packet = func.overloadpacket
        name = str(func)
        if packet in _SYNC_OPS:
            self.record("host read", name)
        elif packet in _INDEX_OPS and len(args) > 1 and any(
                isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8) for i in args[1] or ()):
            self.record("boolean mask", name)
        elif packet is aten.repeat_interleave and kwargs.get("output_size") is None:
            self.record("value-dependent shape", name)
        dims = any(t.dim() for t in host)
        into_host = bool(args) and any(args[0] is t for t in host)
        if packet in _COPY_OPS and on_device and (to_host or (packet is aten.copy_ and into_host)):
            self.record("to host", name)
        elif packet in _COPY_OPS and dims and (to_device or (packet is aten.copy_ and on_device)):
            self.record("from host", name)
        elif on_device and dims:
            self.record("host tensor among device tensors", name)


def _caches() -> list[dict]:
    """The module-level caches of torchvertex (its modules' ``_UPPER_CASE`` dicts), which may
    keep tensors of the run: restored afterwards, so that no other test meets a stand-in
    tensor (found by name, so a restructured module's caches are found too)."""
    found = []
    for name, module in list(sys.modules.items()):
        if name == "torchvertex" or name.startswith("torchvertex."):
            found += [v for k, v in vars(module).items() if k.startswith("_") and k.isupper() and isinstance(v, dict)]
    return found


@contextlib.contextmanager
def stand_in_accelerator() -> Iterator[StandInAccelerator]:
    """Run the block on the stand-in accelerator: ops through :class:`StandInAccelerator`,
    and ``torch.tensor``/``torch.as_tensor`` of host data onto :data:`DEVICE` wrapped (those
    two build device tensors without the dispatcher) and recorded as copies from the host."""
    mode = StandInAccelerator()
    tensor, as_tensor = torch.tensor, torch.as_tensor
    caches = _caches()
    saved = [dict(c) for c in caches]

    def from_host(make: Callable[..., torch.Tensor], name: str) -> Callable[..., torch.Tensor]:
        def build(data: Any, *args: Any, device: Any = None, **kwargs: Any) -> torch.Tensor:
            if _is_device(device) and not isinstance(data, torch.Tensor):
                mode.record("from host", name)
                return OnDevice(make(data, *args, **kwargs))
            return make(data, *args, device=device, **kwargs)

        return build

    torch.tensor, torch.as_tensor = from_host(tensor, "torch.tensor"), from_host(as_tensor, "torch.as_tensor")
    OnDevice.recorder = mode
    try:
        with mode:
            yield mode
    finally:
        torch.tensor, torch.as_tensor = tensor, as_tensor
        OnDevice.recorder = None
        for cache, old in zip(caches, saved):
            cache.clear()
            cache.update(old)


def test_the_stand_in_accelerator_records_host_syncs() -> None:
    """The recorder sees each kind of sync it claims to, and nothing in sync-free code."""
    with stand_in_accelerator() as acc:
        x = torch.arange(6.0, device=DEVICE)
        assert isinstance(x, OnDevice) and x.device == DEVICE
        acc.recording = True
        y = torch.where(x > 2, x * 2, 0.0).cumsum(0)
        y[1:3] += 1.0
        assert not acc.syncs, [str(s) for s in acc.syncs]
        checks: list[tuple[Callable[[], object], str]] = [
            (lambda: float(y.sum()), "aten._local_scalar_dense"), (lambda: bool((y > 1).any()), "host read"),
            (lambda: x[x > 2], "boolean mask"), (lambda: torch.nonzero(x), "aten.nonzero"),
            (lambda: x.unique(), "aten._unique2"), (lambda: x.cpu(), "to host"), (lambda: x.tolist(), "tolist"),
            (lambda: torch.tensor([1.0, 2.0], device=DEVICE), "from host"),
            (lambda: x + torch.ones(6), "host tensor among device tensors"),
            (lambda: torch.equal(x, y), "aten.equal"),
            (lambda: x.repeat_interleave(x.long()), "repeat_interleave"),
        ]
        for fn, what in checks:
            acc.syncs.clear()
            fn()
            assert acc.syncs and what in str(acc.syncs[0]), (what, [str(s) for s in acc.syncs])
        assert float((torch.ones(2, device=DEVICE) * 3).sum()) == 6.0


#: The tiny sheet of ``conf/experiment/budding.yaml``; the study's step (``dt_max = 0.01``,
#: ``max_step = 0.02``) with a check every 50 steps, as the committed phase diagram runs
#: (``experiments/pinchoff_phase_diagram/run.sh``), and two time-series records per window.
_TINY = SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.3, max_sides=16)
_DYNAMICS = dataclasses.replace(budding._default_dynamics(), record_every=25, check_every=50)


def _two_checks(device: str, acc: StandInAccelerator | None = None) -> tuple[RunState, torch.Tensor]:
    """The budding batch run up to its second check (the window between the first two
    recorded by ``acc`` when given), and the T1 count ``[B]`` at the first check."""
    config = budding.Config(T=(8.0,), n_seeds=4, f=0.5, compare_2d=False, tissue=_TINY, dynamics=_DYNAMICS,
                            device=device)
    cfg = config.dynamics
    ens = budding.ensemble_of(config)
    topo = ens.topology
    topo.skip_idle = False
    topo.flush_every = 100 * cfg.check_every  # no flush inside the window (module docstring)
    state = integrate(RunState.start(ens.tissue, cfg), ens.source, cfg, ens.ext, topo, until=cfg.check_every)
    topo.take_events()  # the check: the runner takes the event log here
    t1_first = state.tissue.n_t1.clone()
    if acc is not None:
        acc.recording = True
    state = integrate(state, ens.source, cfg, ens.ext, topo, until=state.step + cfg.check_every)
    if acc is not None:
        acc.recording = False
    return state, t1_first


def test_no_host_sync_between_two_checks_of_the_budding_loop() -> None:
    """Between two checks of the budding study's step loop (eager, GPU path of the T1
    pass), not one op syncs the host (module docstring); a failure lists each recorded op
    with the torchvertex frames it came from. The stand-in run is the CPU run, bit for bit."""
    with stand_in_accelerator() as acc:
        state, t1_first = _two_checks(str(DEVICE), acc)
        assert isinstance(state.tissue.x, OnDevice)
        x, next_, n_t1, status = (getattr(state.tissue, k).inner.clone() for k in ("x", "next", "n_t1", "status"))
        t1_window = n_t1 - t1_first.inner
    syncs = collections.Counter(str(s) for s in acc.syncs)
    report = "\n".join(f"{n} x {s}" for s, n in syncs.most_common())
    steps = _DYNAMICS.check_every
    assert not syncs, f"{sum(syncs.values())} host syncs in the {steps} steps between two checks:\n{report}"
    assert state.step == 2 * steps
    assert bool((t1_window > 0).all()), f"T1s in the window per tissue: {t1_window.tolist()}"
    assert bool((status == RUNNING).all()), "every tissue should still be running through the window"
    cpu, _ = _two_checks("cpu")  # the stand-in device computes what the CPU computes
    assert torch.equal(cpu.tissue.x, x) and torch.equal(cpu.tissue.next, next_)
