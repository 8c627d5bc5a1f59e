"""The shortest live edges of a job's final tissues and the valence of their two vertices.

``python experiments/pinchoff_phase_diagram/short_edges.py JOB_DIR [N]`` reads
``JOB_DIR/final.h5`` (the job's final geometry, kept locally) and prints, per tissue, its
``N`` (default 5) shortest live edges with the number of live edges at each end, and the
histogram of vertex valences. It is how the README's account of the ``merge_after``
failures (edges of 10⁻⁶ beside four-fold vertices) was read off the ablation's tissues.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

import torch

from torchvertex.geometry import edge_lengths
from torchvertex.trajectory import read_tissue


def main(job: Path, n: int = 5) -> None:
    tissue = read_tissue(job / "final.h5")
    lengths = edge_lengths(tissue).masked_fill(~tissue.edge_alive, float("inf"))
    ends = tissue.origin.long().view(tissue.batch_size, -1, 2)  # [B, E, 2]: the two half-edges' origins
    live = tissue.edge_alive.unsqueeze(-1).expand_as(ends)
    valence = torch.zeros(tissue.batch_size, tissue.n_vertices, dtype=torch.long)
    valence.scatter_add_(1, torch.where(live, ends, 0).flatten(1), live.flatten(1).long())
    for b in range(tissue.batch_size):
        order = torch.argsort(lengths[b])[:n]
        short = ", ".join(f"{lengths[b, e]:.1e} ({valence[b, ends[b, e, 0]]}-{valence[b, ends[b, e, 1]]})"
                          for e in order.tolist())
        hist = Counter(valence[b][tissue.vertex_alive[b]].tolist())
        print(f"tissue {b}: shortest edges (valences) {short}; vertices by valence {dict(sorted(hist.items()))}")


if __name__ == "__main__":
    main(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 5)
