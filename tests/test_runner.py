"""The ensemble runner: compaction and resume are exact (issue 14, item 2)."""

import dataclasses

import pandas as pd
import pytest
import torch

from torchvertex import DynamicsConfig, simulate
from torchvertex.dynamics import RunState
from torchvertex.runner import run_ensemble, state_at
from torchvertex.settings import SheetConfig
from torchvertex.studies import budding
from torchvertex.tissue import RUNNING, Tissue
from torchvertex.trajectory import Trajectory, TrajectoryWriter

TINY = SheetConfig(nx=8, ny=9, patch_radius=1.6, z_noise=0.3, max_sides=16)


def _config(**changes) -> budding.Config:
    dyn = dataclasses.replace(budding.Config().dynamics, t_max=2.5, check_every=20, record_every=10)
    base = budding.Config(T=(1.0, 8.0), n_seeds=1, compare_2d=True, tissue=TINY, dynamics=dyn,
                          save_geometry=False, compact_every=0)
    return dataclasses.replace(base, **changes)


def assert_same_tissue(a: Tissue, b: Tissue) -> None:
    for f in dataclasses.fields(Tissue):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, torch.Tensor):
            assert torch.equal(x, y), f.name
        else:
            assert x == y, f.name


@pytest.fixture(scope="module")
def uncompacted():
    return budding.run(_config())


def test_compaction_equals_the_uncompacted_run(uncompacted):
    compacted = budding.run(_config(compact_every=40))
    a, b = uncompacted, compacted
    # tissues finish at different times, so compaction really dropped some of them
    assert a["results"]["outcome"].nunique() > 1 and b["tissue_steps"] < a["tissue_steps"]
    assert int(a["results"]["n_t1"].max()) > 0 and len(a["events"]) > 0
    pd.testing.assert_frame_equal(a["results"].drop(columns="wall_time"), b["results"].drop(columns="wall_time"),
                                  check_exact=True)
    pd.testing.assert_frame_equal(a["timeseries"], b["timeseries"], check_exact=True)
    pd.testing.assert_frame_equal(a["events"], b["events"], check_exact=True)
    assert_same_tissue(a["tissue"], b["tissue"])


def test_the_last_running_tissue_keeps_a_frozen_companion_in_compiled_runs(uncompacted, monkeypatch):
    """Compiled, a compaction leaves the last running tissue a stopped companion (a batch of
    one would recompile every function): the run still equals the uncompacted one bit for
    bit and counts the same tissue-steps as compaction without it. (The rule is keyed on
    ``dynamics.compile``; here it is forced on an eager run.)"""
    from torchvertex import runner

    plain = budding.run(_config(compact_every=40))
    kept, padded = runner._kept_rows, runner._padded
    companions = []

    def kept_rows(stopped, compiled):
        keep = kept(stopped, True)
        companions.append(len(keep) == 2 and int((~stopped).sum()) == 1)
        return keep

    monkeypatch.setattr(runner, "_kept_rows", kept_rows)
    monkeypatch.setattr(runner, "_padded", lambda status, compiled: padded(status, True))
    paired = budding.run(_config(compact_every=40))
    assert any(companions)
    a, b = uncompacted, paired
    pd.testing.assert_frame_equal(a["results"].drop(columns="wall_time"), b["results"].drop(columns="wall_time"),
                                  check_exact=True)
    pd.testing.assert_frame_equal(a["timeseries"], b["timeseries"], check_exact=True)
    pd.testing.assert_frame_equal(a["events"], b["events"], check_exact=True)
    assert_same_tissue(a["tissue"], b["tissue"])
    assert b["tissue_steps"] == plain["tissue_steps"] < a["tissue_steps"]


def test_rows_and_events_agree(uncompacted):
    res, ev = uncompacted["results"], uncompacted["events"]
    t1 = ev[ev["kind"] == "t1"].groupby("tissue").size().reindex(res["tissue"]).fillna(0).to_numpy()
    assert (t1 == res["n_t1"].to_numpy()).all()
    last = uncompacted["timeseries"].groupby("tissue")["step"].max().to_numpy()
    assert (last == res["step_end"].to_numpy()).all()


@pytest.mark.parametrize("with_topology", [True, False])
def test_resume_from_any_frame_is_bit_identical(tmp_path, with_topology):
    # large steps, so that the stability cap (the carried stiffness estimate) sets dt
    config = _config(T=(2.0,), compare_2d=False)
    ens = budding.ensemble_of(config)
    dyn = dataclasses.replace(config.dynamics, t_max=15.0, dt_max=0.5, max_step=1.0, force_tol=1e-7)
    if not with_topology:
        ens.topology = None
    path = tmp_path / "trajectory.h5"
    with TrajectoryWriter(path, every=20, source=ens.source) as rec:
        whole = simulate(ens.tissue, ens.source, dyn, topology=ens.topology, on_check=rec)
    if with_topology:
        assert int(whole.tissue.n_t1.sum()) > 0
    tr = Trajectory(path)
    frames = [i for i in range(1, tr.n_frames) if bool((tr.tissue(i).status == RUNNING).all())]
    assert len(frames) >= 3
    for frame in (frames[0], frames[len(frames) // 2], frames[-1]):
        state = state_at(tr, frame)
        assert state.step == int(tr.steps[frame])
        topo = budding.ensemble_of(config).topology if with_topology else None
        rest = simulate(state.tissue, tr.source(), dyn, topology=topo, state=state)
        assert rest.steps == whole.steps
        assert_same_tissue(rest.tissue, whole.tissue)
    # without the controller state the continuation differs (the old behaviour)
    cold = RunState.restore(tr.tissue(2), int(tr.steps[2]))
    rest = simulate(cold.tissue, tr.source(), dyn, topology=budding.ensemble_of(config).topology
                    if with_topology else None, state=cold)
    assert not torch.equal(rest.tissue.x, whole.tissue.x)


def test_a_job_resumed_from_its_trajectory_equals_the_whole_job(tmp_path):
    config = _config()
    whole = run_ensemble(budding.ensemble_of(config), config.dynamics, tmp_path / "a", trajectory_every=40,
                         save_geometry=False)
    tr = Trajectory(tmp_path / "a" / "trajectory.h5")
    state = state_at(tr, 3)
    rest = run_ensemble(budding.ensemble_of(config), config.dynamics, tmp_path / "b", state=state,
                        save_geometry=False)
    assert_same_tissue(rest.tissue, whole.tissue)
    later = rest.results[["tissue", "outcome", "t_end", "step_end", "energy", "n_t1"]]
    pd.testing.assert_frame_equal(later, whole.results[later.columns], check_exact=True)


def test_compaction_must_follow_the_checks():
    with pytest.raises(ValueError, match="multiple of dynamics.check_every"):
        run_ensemble(budding.ensemble_of(_config()), DynamicsConfig(check_every=30), compact_every=40)


def test_a_pass_with_a_life_cycle_per_row_follows_the_compaction_of_its_batch():
    """A life cycle whose preferred areas differ per tissue (a stacked pattern) is per-row
    state of the pass: the runner copies and selects the pass when it compacts the batch
    (it kept the whole batch's table, and the T2 step failed on the shapes)."""
    import torchvertex as tv
    from torchvertex.growth import GrowthConfig
    from torchvertex.runner import _row_free
    from torchvertex.topology import T1Pass

    growth = GrowthConfig(growth_rate={"cell": 0.1})
    stacked = tv.Pattern.stack([tv.uniform_pattern(("cell",), A0=a) for a in (2.0, 2.6)]).with_life(growth)
    shared = tv.uniform_pattern(("cell",), A0=2.0).with_life(growth)
    assert not _row_free(T1Pass(life=stacked.life)) and _row_free(T1Pass(life=shared.life))
    tp = T1Pass(life=stacked.life)
    tp.select([1])
    assert tp.life.A0.shape[0] == 1 and float(tp.life.A0[0, 0]) == 2.6
