"""Objects: meshes in mm, their symmetries (read from BOP ``models_info``, whose format is ``bop.io``'s), surface
fragments, and the procedural object set."""

from epos_lightning.objects.fragments import (
    Fragments,
    furthest_point_fragments,
    load_or_compute_fragments,
    nearest_fragment,
)
from epos_lightning.objects.model import (
    ObjectModel,
    load_mesh,
    load_models,
    save_models,
    symmetry_transformations,
)

__all__ = [
    "Fragments",
    "ObjectModel",
    "furthest_point_fragments",
    "load_mesh",
    "load_models",
    "load_or_compute_fragments",
    "nearest_fragment",
    "save_models",
    "symmetry_transformations",
]
