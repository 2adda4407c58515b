"""Write the built-in meshes of `assets/` (run from the repository root; no downloads)."""

from pathlib import Path

import trimesh

here = Path(__file__).parent
trimesh.creation.icosphere(subdivisions=3).export(here / "sphere.obj")
cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
cube.unmerge_vertices()  # flat faces: each face gets its own vertices and normal
cube.export(here / "cube.obj")
trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=48, minor_sections=24).export(here / "torus.obj")
