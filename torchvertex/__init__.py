"""torchvertex: batched 3D vertex-model simulations of epithelial sheets in PyTorch.

The public API: build a batch (:class:`Tissue`, :func:`hex_sheet`), give it parameters
(:class:`Params` or a :class:`Pattern` of cell types), evaluate :func:`energy` and
:func:`forces`, and advance it with :func:`simulate` or minimise it with :func:`relax`.
"""

from .boundary import confine_to_plane, constrain, equilibrium_side, hexagon_cell_energy
from .dynamics import DynamicsConfig, FireConfig, SimResult, relax, simulate, step
from .energy import energy, energy_and_forces, energy_terms, forces
from .errors import ConfigError, FileFormatError, MeshError, ParameterError, TorchvertexError
from .geometry import Geometry, cell_centroids, edge_lengths, edge_midpoints, geometry, max_height, tissue_geometry
from .params import Params
from .patterning import MidlineProfile, Pattern, Ramp, uniform_pattern
from .tissue import STATUS_NAMES, Tissue, hex_sheet
from .topology import PinchCriterion, StochasticResolution, T1Pass, check_topology, transition

_RENDER = ("plot_tissue_3d", "plot_top_view", "plot_side_section", "plot_batch", "render_movie", "write_run_figures")
#: Names loaded on first use, by module: ``import torchvertex`` loads neither matplotlib,
#: h5py, meshio nor scipy.
_LAZY = {
    "render": _RENDER,
    "trajectory": ("Trajectory", "TrajectoryWriter", "read_tissue", "write_tissue"),
    "export": ("export_trajectory", "read_mesh", "write_vtu"),
    "stability": ("hessian", "leading_eigenvalue", "linear_stability"),
    "sensitivity": ("critical_parameter", "eigenvalue_gradient", "equilibrium_gradient", "run_gradient"),
}


def __getattr__(name: str) -> object:
    """Rendering, trajectory, export, stability and sensitivity functions load their libraries on first use."""
    import importlib

    for module, names in _LAZY.items():
        if name in names:
            return getattr(importlib.import_module(f"{__name__}.{module}"), name)
    raise AttributeError(f"module 'torchvertex' has no attribute {name!r}")


__version__ = "0.2.0"

__all__ = [
    "STATUS_NAMES", "ConfigError", "DynamicsConfig", "FileFormatError", "FireConfig", "Geometry", "MeshError",
    "MidlineProfile", "ParameterError", "Params", "Pattern", "Ramp", "SimResult", "Tissue", "TorchvertexError",
    "cell_centroids", "confine_to_plane", "constrain", "edge_lengths", "edge_midpoints", "energy",
    "energy_and_forces", "energy_terms", "equilibrium_side", "forces", "geometry", "hex_sheet",
    "hexagon_cell_energy", "max_height", "relax", "simulate", "step", "tissue_geometry", "uniform_pattern",
    "Trajectory", "TrajectoryWriter", "read_tissue", "write_tissue", "export_trajectory", "read_mesh", "write_vtu",
    "PinchCriterion", "StochasticResolution", "T1Pass", "check_topology", "transition",
    "hessian", "leading_eigenvalue", "linear_stability",
    "critical_parameter", "eigenvalue_gradient", "equilibrium_gradient", "run_gradient",
    *_RENDER,
]
