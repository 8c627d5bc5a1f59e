"""Is a long budding tissue the same bits in a batch of 2 and a batch of 8?

``python benchmarks/check_batch_invariance.py N`` runs the budding job (docs/physics.md §8 sheet,
f = 0.5, T = 5.5, c = 0) for N steps twice: seed 1 with its 2D twin, and seeds 0–3 with
their twins; it prints whether seed 1's 3D tissue has the same positions in both, the
largest difference, both clocks and T1 counts. Measured before the closed loops of
:mod:`torchvertex.energy`: equal at N = 400, 3000, 4200, 5e-14 apart at N = 4600 (with
``compact_every`` 200 and 0 alike; the cause was the loop width, located with
``locate_batch_dependence.py``); after them: equal at N = 4600 (difference 0.0).
"""

import dataclasses
import sys

import torch

from torchvertex.config import SheetConfig
from torchvertex.studies import budding

torch.set_num_threads(1)
N = int(sys.argv[1])
res = []
for n_seeds, seed0, idx in ((1, 1, 0), (4, 0, 1)):
    base = budding.Config()
    cfg = budding.Config(T=(5.5,), seed=seed0, n_seeds=n_seeds, c=0.0, f=0.5, compare_2d=True,
                         tissue=SheetConfig(nx=20, ny=23, patch_radius=3.1, z_noise=0.1, max_sides=16),
                         dynamics=dataclasses.replace(base.dynamics, t_max=40.0, max_steps=N, check_every=50))
    out = budding.run(cfg)
    res.append(out["tissue"].select([idx]))
a, b = res
print(N, "x equal", torch.equal(a.x, b.x), float((a.x - b.x).abs().max()), float(a.t), float(b.t), int(a.n_t1),
      int(b.n_t1))
