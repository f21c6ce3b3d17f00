"""Objects: meshes in mm, BOP models_info and symmetries, surface fragments, and the procedural object set."""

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
    read_models_info,
    save_models,
    symmetry_transformations,
    write_models_info,
)

__all__ = [
    "Fragments",
    "ObjectModel",
    "furthest_point_fragments",
    "load_mesh",
    "load_models",
    "load_or_compute_fragments",
    "nearest_fragment",
    "read_models_info",
    "save_models",
    "symmetry_transformations",
    "write_models_info",
]
