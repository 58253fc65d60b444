"""The operating region training starts from, and its quasi-random discretisation (paper §5.2.2
steps 1–3; docs/nmpc.md, Operating region).

The plant is run under the NMPC through the training disturbance sequence, two normals are
fitted to its samples and discretised into ``n_points`` initial states and noise vectors, all
kept in one :class:`OperatingRegion` and one ``.npz`` file. By concern:

- :mod:`~distil_jax.region.operating_region`: :class:`RegionSettings`, :class:`RegionFit`,
  :class:`RegionTrajectory`, :class:`OperatingRegion`;
- :mod:`~distil_jax.region.coordinates`: what the normals are fitted over, per plant;
- :mod:`~distil_jax.region.sampling`: Sobol points, truncated normals, Iman–Conover, the noise;
- :mod:`~distil_jax.region.build`: the NMPC run, the fit, the sampling, :func:`build_region`;
- :mod:`~distil_jax.region.io`: :func:`save_region`, :func:`load_region`;
- :mod:`~distil_jax.region.plot`: :func:`plot_region_violin` (paper Fig. 3).
"""

from .build import build_region as build_region
from .build import fit_region as fit_region
from .build import run_operating_region as run_operating_region
from .build import sample_region as sample_region
from .coordinates import AbstractRegionCoordinates as AbstractRegionCoordinates
from .coordinates import ColumnCoordinates as ColumnCoordinates
from .coordinates import StateCoordinates as StateCoordinates
from .coordinates import region_coordinates as region_coordinates
from .io import REGION_FORMAT_VERSION as REGION_FORMAT_VERSION
from .io import load_region as load_region
from .io import save_region as save_region
from .operating_region import OperatingRegion as OperatingRegion
from .operating_region import RegionFit as RegionFit
from .operating_region import RegionSettings as RegionSettings
from .operating_region import RegionTrajectory as RegionTrajectory
from .plot import plot_region_violin as plot_region_violin
from .sampling import iman_conover as iman_conover
from .sampling import sample_noise as sample_noise
from .sampling import sample_truncated_mvn as sample_truncated_mvn
from .sampling import sobol_points as sobol_points
from .sampling import spearman_from_pearson as spearman_from_pearson
from .sampling import truncated_normal_marginals as truncated_normal_marginals
from .sampling import van_der_waerden_scores as van_der_waerden_scores

__all__ = [
    "AbstractRegionCoordinates",
    "ColumnCoordinates",
    "OperatingRegion",
    "REGION_FORMAT_VERSION",
    "RegionFit",
    "RegionSettings",
    "RegionTrajectory",
    "StateCoordinates",
    "build_region",
    "fit_region",
    "iman_conover",
    "load_region",
    "plot_region_violin",
    "region_coordinates",
    "run_operating_region",
    "sample_noise",
    "sample_region",
    "sample_truncated_mvn",
    "save_region",
    "sobol_points",
    "spearman_from_pearson",
    "truncated_normal_marginals",
    "van_der_waerden_scores",
]
