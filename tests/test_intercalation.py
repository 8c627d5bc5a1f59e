"""The single-intercalation study (docs/physics.md §6.3), asserted on real runs.

The default run uses a 10 x 11 sheet with the ramp of case D shortened to 2 and t_max 2.6
(the T1 is local: A and C intercalate at the same times as on the full 16 x 19 sheet; with
so fast a ramp D intercalates just after it ends). The full study, where D intercalates
shortly before its ramp ends, is the slow test
(``python -m pytest tests/test_intercalation.py -m slow``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from torchvertex.studies import intercalation as icl

torch.set_num_threads(1)

SMALL = icl.Config(nx=10, ny=11, ramp_d=2.0, t_max=2.6)


def series(result: icl.Result, case: str) -> pd.DataFrame:
    return result.timeseries[result.timeseries["case"] == case].sort_values("t")


def force_jump(result: icl.Result, case: str) -> float:
    """|F| just after the T1 over |F| just before it."""
    d = series(result, case)
    t1 = float(result.summary.set_index("case").loc[case, "t1_time"])
    before = d[d["t"] < t1 - 1e-9]["force_norm"].iloc[-1]
    after = d[d["t"] >= t1 - 1e-9]["force_norm"].iloc[0]
    return float(after / before)


def check_study(result: icl.Result, config: icl.Config) -> None:
    """Every "must be shown" item of issue 3 for the study."""
    s = result.summary.set_index("case")
    # each of A, C, D: exactly one T1, of the highlighted edge; B none
    for case in ("A", "C", "D"):
        assert s.loc[case, "edge_t1s"] == 1 and s.loc[case, "n_t1"] == 1, case
    ev = result.events
    assert set(ev[ev["kind"] == "t1"]["edge"]) == {result.edge}
    # after its T1 the edge lies between two ordinary cells: the pattern gives it σ = 1 again
    _, pattern, _, _ = icl.build(config)
    sigma = pattern.resolve(result.final).sigma[:, result.edge]
    assert torch.allclose(sigma[[0, 2, 3]], torch.ones(3, dtype=sigma.dtype))
    # A: the energy decreases monotonically (also across the T1), |F| jumps at the T1
    e_a = series(result, "A")["excess_energy"].to_numpy()
    assert np.all(np.diff(e_a) <= 1e-12)
    assert force_jump(result, "A") > 1.5
    # B: no T1, no neighbour exchange (the edge merges into a 4-fold vertex), ends higher
    assert s.loc["B", "n_t1"] == 0 and s.loc["B", "edge_t1s"] == 0
    assert list(ev[ev["case"] == "B"]["kind"]) == ["merge"]
    final = result.final
    a, b, c, d = (int(v) for v in ev[ev["case"] == "A"][["lost_a", "lost_b", "gained_a", "gained_b"]].iloc[0])
    pairs_b = {frozenset(f) for f, alive in zip(final.edge_faces[1].tolist(), final.edge_alive[1].tolist(),
                                               strict=True) if alive}
    assert frozenset((c, d)) not in pairs_b and frozenset((a, b)) not in pairs_b
    for case in ("A", "C", "D"):
        assert s.loc["B", "final_excess_energy"] > s.loc[case, "final_excess_energy"] + 0.02, case
    # C and D: the energy rises while σ is ramped
    for case, ramp in (("C", config.ramp_c), ("D", config.ramp_d)):
        d_ = series(result, case)
        rising = d_[d_["t"] <= 0.8 * ramp]["excess_energy"].to_numpy()
        assert np.all(np.diff(rising) >= -1e-12) and rising[-1] > rising[0] + 0.3, case
        assert force_jump(result, case) > 1.5, case


def test_single_intercalation_small_sheet(tmp_path):
    result = icl.run(SMALL, out_dir=tmp_path)
    check_study(result, SMALL)
    s = result.summary.set_index("case")
    assert 0.5 < s.loc["A", "t1_time"] < 1.5 and 1.0 < s.loc["C", "t1_time"] < 2.0
    for name in ("intercalation_timeseries.parquet", "intercalation_events.csv", "intercalation_summary.csv",
                 "intercalation_cases.png", "intercalation_energy.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert set(result.figures) == {"cases", "overlay"}


@pytest.mark.slow
def test_single_intercalation_full_study(tmp_path):
    config = icl.Config()
    result = icl.run(config, out_dir=tmp_path)
    check_study(result, config)
    s = result.summary.set_index("case")
    # docs/physics.md §8: a T1 at a time of order 1 for A and C, shortly before t = 10 for D
    assert 0.5 < s.loc["A", "t1_time"] < 1.5 and 1.0 < s.loc["C", "t1_time"] < 2.0
    assert 0.9 * config.ramp_d < s.loc["D", "t1_time"] < config.ramp_d
    print(f"study wall time {result.wall_time:.1f} s; T1 times {s['t1_time'].to_dict()}")


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="dt"):
        icl.Config(dt=0.0)
    with pytest.raises(ValueError, match="4 x 4"):
        icl.Config(nx=2)
