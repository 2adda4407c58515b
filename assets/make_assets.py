"""Write the built-in meshes of `assets/` (run from the repository root; no downloads).

sphere.obj, cube.obj, torus.obj: plain meshes. creature.glb: the dinosaur stand-in of
`jaxraster._assets.creature` (normals, uvs, its skin texture embedded). plane.obj with plane.mtl and
plane.png: the seed's two-triangle textured plane (`jaxraster._assets.textured_plane`).
"""

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from jaxraster._assets import creature, textured_plane

here = Path(__file__).parent
trimesh.creation.icosphere(subdivisions=3).export(here / "sphere.obj")
cube = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
cube.unmerge_vertices()  # flat faces: each face gets its own vertices and normal
cube.export(here / "cube.obj")
trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=48, minor_sections=24).export(here / "torus.obj")


def to_image(texture) -> Image.Image:
    return Image.fromarray(np.round(np.asarray(texture) * 255).astype(np.uint8))


mesh = creature()
trimesh.Trimesh(
    np.asarray(mesh.positions),
    np.asarray(mesh.faces),
    vertex_normals=np.asarray(mesh.normals),
    visual=trimesh.visual.TextureVisuals(uv=np.asarray(mesh.uvs), image=to_image(mesh.texture)),
    process=False,
).export(here / "creature.glb")

# The plane is written by hand: four vertices, one material, its texture beside it.
plane = textured_plane()
to_image(plane.texture).save(here / "plane.png")
(here / "plane.mtl").write_text("newmtl plane\nKa 1 1 1\nKd 1 1 1\nmap_Kd plane.png\n")
lines = ["mtllib plane.mtl", "usemtl plane"]
lines += [f"v {x:g} {y:g} {z:g}" for x, y, z in np.asarray(plane.positions)]
lines += [f"vt {u:g} {v:g}" for u, v in np.asarray(plane.uvs)]
lines += [f"vn {x:g} {y:g} {z:g}" for x, y, z in np.asarray(plane.normals)]
lines += ["f " + " ".join(f"{i + 1}/{i + 1}/{i + 1}" for i in face) for face in np.asarray(plane.faces)]
(here / "plane.obj").write_text("\n".join(lines) + "\n")
