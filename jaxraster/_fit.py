"""Inverse rendering: an image as a function of a few scene parameters, and its residuals for optimistix.

`renderer` closes `render` over a whole scene and picks out the parameters to optimise with an
`equinox.tree_at`-style `where`; the result is an `equinox.Module`, so its arrays (mesh, uniforms,
precomputed fragments) are traced, not baked into the program, and a solver compiles it once.
`ImageResiduals` turns a renderer and a target image into the residual function of
`optimistix.least_squares` (`fn(y, args)`) and, through `.loss`, the scalar of `optimistix.minimise`.

```python
image = jr.renderer(*jr.phong_shaders(), attributes, faces, uniforms, resolution=(256, 256),
                    where=lambda attributes, uniforms: uniforms.lights[0].position, fixed_fragments=True)
fit = optx.least_squares(jr.ImageResiduals(image, target), optx.LevenbergMarquardt(1e-6, 1e-6), y0)
```
"""

from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int, PyTree

from ._checks import check_faces, check_resolution
from ._rasterize import Fragments, rasterize
from ._render import fragment_stage, render, vertex_stage
from ._soft import SoftRaster

_vertex_stage = eqx.filter_jit(vertex_stage)


class Renderer(eqx.Module):
    """`params -> image`: `render` of a fixed scene in which `where` selects what `params` replaces.

    Made by `renderer`, which documents the fields. Calling it is `equinox.filter_jit`-compiled: a
    new `params` of the same shapes (or a new renderer of the same settings and shapes) reuses the
    trace, also inside a solver's loop.
    """

    vertex_shader: Callable
    fragment_shader: Callable
    attributes: PyTree
    faces: Int[Array, "F 3"]
    uniforms: Any
    where: Callable[[PyTree, Any], PyTree]
    resolution: tuple[int, int]
    background: Float[Array, " C"] | None
    perspective: bool
    cull_backfaces: bool
    clip: bool
    fragments: Fragments | None
    soft: SoftRaster | None

    def scene(self, params: PyTree) -> tuple[PyTree, Any]:
        """`(attributes, uniforms)` with the parts that `where` selects replaced by `params`."""
        return eqx.tree_at(lambda scene: self.where(*scene), (self.attributes, self.uniforms), params)

    @eqx.filter_jit
    def __call__(self, params: PyTree) -> Float[Array, "H W C"]:
        attributes, uniforms = self.scene(params)
        if self.fragments is None:
            return render(
                self.vertex_shader, self.fragment_shader, attributes, self.faces, uniforms, resolution=self.resolution,
                background=self.background, perspective=self.perspective, cull_backfaces=self.cull_backfaces,
                clip=self.clip, soft=self.soft,
            )
        _, varyings = vertex_stage(self.vertex_shader, attributes, uniforms)
        return fragment_stage(
            self.fragment_shader, varyings, self.fragments, self.faces, uniforms, background=self.background,
            perspective=self.perspective,
        )

def renderer(
    vertex_shader: Callable,
    fragment_shader: Callable,
    attributes: PyTree,
    faces: Int[ArrayLike, "F 3"],
    uniforms: Any,
    *,
    where: Callable[[PyTree, Any], PyTree],
    resolution: tuple[int, int],
    background: Float[ArrayLike, " C"] | None = None,
    perspective: bool = True,
    cull_backfaces: bool = False,
    clip: bool = True,
    fixed_fragments: bool = False,
    soft: SoftRaster | None = None,
) -> Renderer:
    """The image of a scene as a function of some of its arrays, for fitting them to target images.

    **Arguments:** as `render`, and (keyword only):

    - `where`: `(attributes, uniforms) -> the parts that the renderer's argument replaces`, as in
      `equinox.tree_at`: e.g. `lambda a, u: u.lights[0].position`, or a tuple of several parts.
    - `fixed_fragments`: rasterize once, here, with the scene as given, and reuse those `Fragments`
      (triangle ids, barycentrics, depth) on every call: only the vertex shader, the interpolation
      and the fragment shader run per call. Exactly `render` for parameters that do not move vertices
      on screen (lights, materials, textures, colours with the built-in shaders); parameters that do
      move them get neither a new image nor a gradient through the barycentrics. Default False:
      every call is the whole `render` (whose gradients hold visibility fixed anyway).
    - `soft`: as in `render`: the soft z-test and soft coverage, for parameters that move geometry
      (poses, shapes) and need occlusion and silhouette gradients. Not with `fixed_fragments`.

    **Returns:** a `Renderer`, `params -> (H, W, C) image`, differentiable in `params` (forward and
    reverse mode, so `optimistix` may build its Jacobians either way).
    """
    resolution = check_resolution(resolution)
    faces = check_faces(faces)
    background = None if background is None else jnp.asarray(background)
    fragments = None
    if fixed_fragments and soft is not None:
        raise ValueError("fixed_fragments and soft exclude each other: soft layers move with the geometry")
    if fixed_fragments:
        pos_clip, _ = _vertex_stage(vertex_shader, attributes, uniforms)
        fragments = rasterize(pos_clip, faces, resolution=resolution, cull_backfaces=cull_backfaces, clip=clip)
    return Renderer(vertex_shader, fragment_shader, attributes, faces, uniforms, where, resolution, background,
                    perspective, cull_backfaces, clip, fragments, soft)


class ImageResiduals(eqx.Module):
    """`render(params) - target` (times `weight`), the residual function for `optimistix.least_squares`.

    - `render`: `params -> image`, e.g. a `Renderer`, or a sequence of them (several views of one
      scene; then `target` and `weight` are sequences too and the residual is a tuple).
    - `target`: the image(s) to match, shaped as `render`'s output.
    - `weight`: per-pixel weights broadcast against the image(s) (e.g. `(H, W, 1)` masks), or `None`.

    An `equinox.Module`: the target and the renderer's arrays are traced, so a new target of the same
    shape does not recompile a solver. Called as `fn(y, args)` (`args` is ignored); `loss(y, args)`
    is `0.5 * sum(residual ** 2)`, for `optimistix.minimise` (BFGS, `OptaxMinimiser`).
    """

    render: Callable[[PyTree], Array] | Sequence[Callable[[PyTree], Array]]
    target: PyTree[Array]
    weight: PyTree[Array] | None = None

    def __call__(self, params: PyTree, args: Any = None) -> PyTree[Array]:
        if isinstance(self.render, Sequence):
            images = tuple(render(params) for render in self.render)
            target = tuple(self.target)
            weight = (None,) * len(images) if self.weight is None else tuple(self.weight)
        else:
            images, target, weight = (self.render(params),), (self.target,), (self.weight,)
        residuals = tuple(i - t if w is None else (i - t) * w for i, t, w in zip(images, target, weight))
        return residuals if isinstance(self.render, Sequence) else residuals[0]

    def loss(self, params: PyTree, args: Any = None) -> Float[Array, ""]:
        """Half the sum of squared residuals."""
        return 0.5 * sum(jnp.sum(r * r) for r in jax.tree.leaves(self(params, args)))
