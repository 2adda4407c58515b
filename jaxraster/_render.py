"""render(): a vertex shader, rasterize, interpolate and a fragment shader, as one jit-compiled function.

Shaders are plain functions of *one* vertex or *one* fragment (GLSL's model); `render` vmaps them:

- `vertex_shader(attributes, uniforms) -> (pos_clip, varyings)`: `attributes` is a pytree holding
  one vertex's attributes (each leaf of the `attributes` given to `render`, minus its leading `V`
  axis), `pos_clip` the `(4,)` clip-space position and `varyings` a pytree of float arrays.
- `fragment_shader(varyings, uniforms) -> color`: `varyings` as the vertex shader returned them,
  interpolated at one pixel centre; `color` a `(C,)` float array.

`uniforms` is any pytree, the same for every vertex and fragment. Every array in `attributes` and
`uniforms` is traced (differentiable, no recompilation for new values); shader objects and other
Python values are static. What the shaders compute is therefore fixed when `render` is traced: the
built-in shaders (`phong_shaders`) read the scene's pytree structure (which attributes exist, whether
there is a texture, whether the material has a specular term) and emit only the varyings and the work
that scene needs.
"""

from collections.abc import Callable, Mapping
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int, PyTree

from ._checks import check_faces, check_resolution, checked_jit
from ._interpolate import interpolate
from ._rasterize import Fragments, rasterize
from ._shading import Light, Material, as_lights, phong, phong_terms
from ._soft import Layers, SoftRaster, blend_layers, rasterize_layers
from ._texture import FILTERS, WRAPS, sample_texture
from ._transforms import normal_matrix

SHADINGS = ("unlit", "vertex", "fragment")
ATTRIBUTES = ("position", "normal", "uv", "color")


def _optional_array(x):
    return None if x is None else jnp.asarray(x)


class Uniforms(eqx.Module):
    """What the built-in shaders read besides the vertex attributes. Arrays are traced.

    - `model`, `view`, `projection`: `(4, 4)` matrices (`look_at`, `perspective`, ...). Lighting is
      in world space: positions are moved by `model`, normals by its inverse transpose, and the camera
      sits at `inverse(view) @ (0, 0, 0, 1)`.
    - `lights`: a light or a sequence of lights (`PointLight`, `DirectionalLight`), world space.
    - `material`: the `Material`; needed by lit shading, optional for `"unlit"`.
    - `texture`: `(Ht, Wt, C)` float image, row 0 at the top (`sample_texture`), or `None`. It is
      sampled at the `"uv"` attribute, which it requires; the built-in shaders use its first three
      channels (one or two channels: the first, as grey).
    """

    model: Float[Array, "4 4"] = eqx.field(converter=jnp.asarray)
    view: Float[Array, "4 4"] = eqx.field(converter=jnp.asarray)
    projection: Float[Array, "4 4"] = eqx.field(converter=jnp.asarray)
    lights: tuple[Light, ...] = eqx.field(converter=as_lights, default=())
    material: Material | None = None
    texture: Float[Array, "Ht Wt C"] | None = eqx.field(converter=_optional_array, default=None)


def _rgb(x: Float[Array, " C"]) -> Float[Array, "3"]:
    """The first three channels of `x`, or its first channel as grey when it has fewer than three."""
    return x[:3] if x.shape[0] >= 3 else jnp.broadcast_to(x[:1], (3,))


def _product(factors: list[Array | None]) -> Array | None:
    """The product of the factors that are present; `None` if none is."""
    present = [f for f in factors if f is not None]
    if not present:
        return None
    out = present[0]
    for f in present[1:]:
        out = out * f
    return out


def _present(**values) -> dict:
    """The keyword arguments that are not None."""
    return {name: value for name, value in values.items() if value is not None}


def camera_position(view: Float[ArrayLike, "4 4"]) -> Float[Array, "3"]:
    """World-space camera position of the view matrix `view`: `inverse(view) @ (0, 0, 0, 1)`."""
    view = jnp.asarray(view)
    return jnp.linalg.solve(view, jnp.zeros(4, view.dtype).at[3].set(1))[:3]


class PhongVertexShader(eqx.Module):
    """The built-in vertex shader (see `phong_shaders`).

    Attributes it reads (per vertex, model space): `"position"` `(3,)` (required), `"normal"` `(3,)`
    (required unless unlit), `"uv"` `(2,)` (read only with a texture), `"color"` `(C,)` (optional).
    Varyings it emits, by `shading`, only those the scene uses: `"unlit"`: `"color"`, `"uv"`;
    `"fragment"`: `"position"`, `"normal"` (world space), `"color"`, `"uv"`; `"vertex"` (Gouraud):
    `"color"` alone without a texture, else `"uv"`, `"diffuse"` and, with a specular term, `"specular"`.
    """

    shading: Literal["unlit", "vertex", "fragment"] = "fragment"
    blinn: bool = False

    def __check_init__(self):
        if self.shading not in SHADINGS:
            raise ValueError(f"shading must be one of {SHADINGS}, got {self.shading!r}")

    def __call__(self, attributes: Mapping[str, Array], uniforms: Uniforms) -> tuple[Float[Array, "4"], dict]:
        textured = _check_inputs(attributes, uniforms, lit=self.shading != "unlit")
        position = attributes["position"]
        color = None if attributes.get("color") is None else _rgb(attributes["color"])
        clip = uniforms.projection @ uniforms.view @ uniforms.model
        pos_clip = clip[:, :3] @ position + clip[:, 3]
        uv = attributes["uv"] if textured else None
        if self.shading == "unlit":
            return pos_clip, _present(uv=uv, color=color)
        world = uniforms.model[:3, :3] @ position + uniforms.model[:3, 3]
        normal = normal_matrix(uniforms.model) @ attributes["normal"]
        if self.shading == "fragment":
            return pos_clip, _present(position=world, normal=normal, uv=uv, color=color)
        # Gouraud: light the vertex. With a texture, pass on the two factors the texel multiplies and adds to.
        eye = camera_position(uniforms.view)
        if not textured:
            return pos_clip, {"color": phong(world, normal, eye, uniforms.lights, uniforms.material, color=color,
                                             blinn=self.blinn)}
        diffuse, specular = phong_terms(world, normal, eye, uniforms.lights, uniforms.material, blinn=self.blinn)
        base = _product([color, uniforms.material.color])
        return pos_clip, _present(uv=uv, diffuse=diffuse if base is None else diffuse * base, specular=specular)


class PhongFragmentShader(eqx.Module):
    """The built-in fragment shader (see `phong_shaders`): returns an RGB `(3,)` colour."""

    shading: Literal["unlit", "vertex", "fragment"] = "fragment"
    blinn: bool = False
    filter: Literal["nearest", "bilinear"] = "bilinear"
    wrap: Literal["repeat", "clamp", "mirror"] = "repeat"

    def __check_init__(self):
        if self.shading not in SHADINGS:
            raise ValueError(f"shading must be one of {SHADINGS}, got {self.shading!r}")
        if self.filter not in FILTERS:
            raise ValueError(f"filter must be one of {FILTERS}, got {self.filter!r}")
        if self.wrap not in WRAPS:
            raise ValueError(f"wrap must be one of {WRAPS}, got {self.wrap!r}")

    def __call__(self, varyings: Mapping[str, Array], uniforms: Uniforms) -> Float[Array, "3"]:
        texel = None
        if "uv" in varyings:
            texel = _rgb(sample_texture(uniforms.texture, varyings["uv"], filter=self.filter, wrap=self.wrap))
        if self.shading == "vertex":
            if texel is None:
                return varyings["color"]
            out = varyings["diffuse"] * texel
            return out + varyings["specular"] if "specular" in varyings else out
        color = _product([varyings.get("color"), texel])
        if self.shading == "unlit":
            material_color = None if uniforms.material is None else uniforms.material.color
            color = _product([color, material_color])
            return jnp.ones((3,), uniforms.model.dtype) if color is None else color
        eye = camera_position(uniforms.view)
        return phong(
            varyings["position"], varyings["normal"], eye, uniforms.lights, uniforms.material, color=color,
            blinn=self.blinn,
        )


def _check_inputs(attributes: Mapping[str, Array], uniforms: Uniforms, *, lit: bool) -> bool:
    """Validate what the built-in shaders read (one vertex); returns whether the texture is sampled."""
    if not isinstance(attributes, Mapping):
        raise TypeError(f"attributes must be a dict for the built-in shaders, got {type(attributes).__name__}")
    unknown = set(attributes) - set(ATTRIBUTES)
    if unknown:
        raise ValueError(f"attributes has unknown keys {sorted(unknown)}; the built-in shaders read {ATTRIBUTES}")
    if not isinstance(uniforms, Uniforms):
        raise TypeError(f"uniforms must be a Uniforms for the built-in shaders, got {type(uniforms).__name__}")
    for name in ["position", "normal"] if lit else ["position"]:
        if attributes.get(name) is None:
            raise ValueError(f"attributes[{name!r}] is required by this shading")
    textured = uniforms.texture is not None
    if textured and attributes.get("uv") is None:
        raise ValueError("uniforms.texture needs texture coordinates: attributes['uv'] of shape (V, 2)")
    for name, size in [("position", 3), ("normal", 3), ("uv", 2), ("color", None)]:
        value = attributes.get(name)
        if value is not None and (value.ndim != 1 or size not in (None, value.shape[0])):
            want = f"(V, {'C' if size is None else size})"
            raise ValueError(f"attributes[{name!r}] must have shape {want}, got per-vertex shape {value.shape}")
    if lit and uniforms.material is None:
        raise ValueError("uniforms.material is required by lit shading ('vertex' or 'fragment')")
    return textured


def phong_shaders(
    *,
    shading: Literal["unlit", "vertex", "fragment"] = "fragment",
    blinn: bool = False,
    filter: Literal["nearest", "bilinear"] = "bilinear",
    wrap: Literal["repeat", "clamp", "mirror"] = "repeat",
) -> tuple[PhongVertexShader, PhongFragmentShader]:
    """The built-in vertex and fragment shaders, for `render(vertex_shader, fragment_shader, ...)`.

    They read `attributes` as a dict (`PhongVertexShader`) and `uniforms` as a `Uniforms`.

    **Arguments:** (all keyword only)

    - `shading`: `"unlit"` (the surface colour alone), `"vertex"` (Gouraud: Phong at the vertices,
      colours interpolated) or `"fragment"` (normals and world positions interpolated, Phong at every
      pixel).
    - `blinn`: Blinn-Phong's half vector instead of Phong's reflected light direction.
    - `filter`, `wrap`: texture sampling modes (`sample_texture`).

    The surface colour is the product of whichever of these the scene has: the `"color"` attribute,
    the texture at the `"uv"` attribute, and `material.color`; white if none.

    **Returns:** `(vertex_shader, fragment_shader)`. Equal settings give equal shaders, so `render`
    does not recompile for a new pair made with the same settings.
    """
    return PhongVertexShader(shading, blinn), PhongFragmentShader(shading, blinn, filter, wrap)


def _check_attributes(attributes: PyTree) -> int:
    """`V`, the leading size shared by every leaf of `attributes`."""
    leaves = jax.tree.leaves(attributes)
    if not leaves:
        raise ValueError("attributes must hold at least one array of shape (V, ...)")
    sizes = set()
    for leaf in leaves:
        if not isinstance(leaf, (jax.Array, np.ndarray)) or leaf.ndim == 0:
            raise ValueError(f"every leaf of attributes must be an array of shape (V, ...), got {leaf!r}")
        sizes.add(leaf.shape[0])
    if len(sizes) != 1:
        raise ValueError(f"every leaf of attributes must have the same leading size V, got sizes {sorted(sizes)}")
    return sizes.pop()


def _interpolate_tree(varyings: PyTree, fragments, faces, perspective: bool) -> PyTree:
    """Interpolate every leaf of `varyings` (each `(V, ...)`) in one pass: `(H, W, ...)` leaves. The
    leaves stay apart, so that the gradient moves only those that are differentiated."""
    leaves, treedef = jax.tree.flatten(varyings)
    num = leaves[0].shape[0]
    parts = interpolate([leaf.reshape(num, -1) for leaf in leaves], fragments, faces, perspective=perspective)
    h, w = parts[0].shape[:2]
    return treedef.unflatten([p.reshape(h, w, *leaf.shape[1:]) for p, leaf in zip(parts, leaves)])


def vertex_stage(vertex_shader, attributes: PyTree, uniforms) -> tuple[Float[Array, "V 4"], PyTree]:
    """The vertex shader over every vertex: `(pos_clip (V, 4), varyings with (V, ...) leaves)`."""
    _check_attributes(attributes)
    pos_clip, varyings = jax.vmap(vertex_shader, in_axes=(0, None))(attributes, uniforms)
    pos_clip = jnp.asarray(pos_clip)
    if pos_clip.ndim != 2 or pos_clip.shape[1] != 4:
        raise ValueError(f"vertex_shader must return a (4,) clip position, got shape {pos_clip.shape[1:]}")
    for leaf in jax.tree.leaves(varyings):
        if not jnp.issubdtype(leaf.dtype, jnp.floating):
            raise TypeError(f"varyings returned by vertex_shader must be floating, got dtype {leaf.dtype}")
    return pos_clip, varyings


def _shade(fragment_shader, varyings: PyTree, fragments: Fragments, faces, uniforms, perspective: bool):
    """Interpolate `varyings` and run the fragment shader at every pixel: `(H, W, C)`."""
    resolution = fragments.triangle_id.shape
    if jax.tree.leaves(varyings):
        per_pixel = _interpolate_tree(varyings, fragments, faces, perspective)
        color = jax.vmap(jax.vmap(fragment_shader, in_axes=(0, None)), in_axes=(0, None))(per_pixel, uniforms)
    else:  # nothing varies: one fragment shader call for the whole image
        color = jnp.asarray(fragment_shader(varyings, uniforms))
        color = jnp.broadcast_to(color, resolution + color.shape)
    if color.ndim != 3:
        raise ValueError(f"fragment_shader must return a (C,) colour, got shape {color.shape[2:]}")
    return color


def _fill(background, color: Array) -> Float[Array, " C"]:
    fill = jnp.zeros(color.shape[-1:], color.dtype) if background is None else jnp.asarray(background, color.dtype)
    if fill.shape != color.shape[-1:]:
        raise ValueError(f"background must have shape {color.shape[-1:]}, got {fill.shape}")
    return fill


def fragment_stage(
    fragment_shader, varyings: PyTree, fragments: Fragments, faces, uniforms, *, background, perspective: bool
) -> Float[Array, "H W C"]:
    """Interpolate `varyings`, run the fragment shader at every pixel, fill the background."""
    color = _shade(fragment_shader, varyings, fragments, faces, uniforms, perspective)
    fill = _fill(background, color)
    hit = fragments.triangle_id >= 0
    return jnp.where(hit[..., None], color, jnp.broadcast_to(fill, color.shape))


def soft_fragment_stage(
    fragment_shader, varyings: PyTree, layers: Layers, faces, uniforms, *, gamma, background, perspective: bool
) -> Float[Array, "H W C"]:
    """`fragment_stage` for every layer of `layers`, blended by the soft z-test (`blend_layers`)."""
    colors = jax.vmap(lambda f: _shade(fragment_shader, varyings, f, faces, uniforms, perspective))(layers.fragments)
    return blend_layers(colors, layers, gamma=gamma, background=_fill(background, colors))


@checked_jit
def render(
    vertex_shader: Callable[[PyTree, Any], tuple[Float[Array, "4"], PyTree]],
    fragment_shader: Callable[[PyTree, Any], Float[Array, " C"]],
    attributes: PyTree,
    faces: Int[ArrayLike, "F 3"],
    uniforms: Any,
    *,
    resolution: tuple[int, int],
    background: Float[ArrayLike, " C"] | None = None,
    perspective: bool = True,
    cull_backfaces: bool = False,
    clip: bool = True,
    soft: SoftRaster | None = None,
) -> Float[Array, "H W C"]:
    """Render triangles through a vertex shader and a fragment shader (module docstring).

    **Arguments:**

    - `vertex_shader`: `(one vertex's attributes, uniforms) -> ((4,) clip position, varyings)`.
    - `fragment_shader`: `(one fragment's interpolated varyings, uniforms) -> (C,) colour`. A shader
      is static: pass the same function or an equal `equinox.Module` to avoid recompiling.
    - `attributes`: pytree of `(V, ...)` arrays, the vertex attributes (for `phong_shaders`, a dict
      with `"position"`, `"normal"`, `"uv"`, `"color"`).
    - `faces`: `(F, 3)` int32 vertex indices.
    - `uniforms`: pytree given unchanged to both shaders (for `phong_shaders`, a `Uniforms`).
    - `resolution`: `(H, W)` static ints. Keyword only.
    - `background`: `(C,)` colour of pixels no triangle covers; zeros by default. Keyword only.
    - `perspective`: perspective-correct interpolation of the varyings (default), or affine in screen
      space if False (OpenGL's `noperspective`). Keyword only.
    - `cull_backfaces`, `clip`: as in `rasterize`. Keyword only.
    - `soft`: `SoftRaster(layers, gamma, sigma)` to shade the `layers` nearest fragments of every
      pixel and blend them with the soft z-test (and, with `sigma`, soft coverage): occlusion (and
      silhouette) gradients, at `layers` times the shading cost. `None` (default): the hard z-test.

    **Returns:** `(H, W, C)` image, row 0 at the top. Differentiable in every array of `attributes`
    and `uniforms` (positions and matrices through the barycentrics, visibility held fixed; with
    `soft`, also through the depths and soft coverage of the layers).
    """
    resolution = check_resolution(resolution)
    faces = check_faces(faces)
    pos_clip, varyings = vertex_stage(vertex_shader, attributes, uniforms)
    if soft is not None:
        layers = rasterize_layers(
            pos_clip, faces, resolution=resolution, layers=soft.layers, sigma=soft.sigma, cull_backfaces=cull_backfaces,
            clip=clip,
        )
        return soft_fragment_stage(
            fragment_shader, varyings, layers, faces, uniforms, gamma=soft.gamma, background=background,
            perspective=perspective,
        )
    fragments = rasterize(pos_clip, faces, resolution=resolution, cull_backfaces=cull_backfaces, clip=clip)
    return fragment_stage(
        fragment_shader, varyings, fragments, faces, uniforms, background=background, perspective=perspective
    )
