"""Phong and Blinn-Phong lighting in world space: lights, materials and the reflection model.

For one white light of intensity 1 the colour of a surface point is exactly the seed's

    c = (Ia + Id) * color + Is * white,    Ia = Ka,
    Id = Kd * clamp(<n, u_L>, 0, 1),    Is = Ks * clamp(<s, t>, 0, 1) ** e_s,

with `n` the unit normal, `u_L` the unit vector to the light, `t = 2 <n, u_L> n - u_L` the light
direction reflected about `n`, and `s` the unit vector to the camera. Several lights add their
diffuse and specular terms, each scaled by its `intensity * color`; the ambient term is counted once.
Point lights do not fall off with distance. As in the seed, the specular term is not masked where the
light is behind the surface (`<n, u_L> < 0`).

Blinn-Phong replaces `<s, t>` by `<n, h>`, `h` the unit half vector of `u_L` and `s`.

The functions here shade one point; `jax.vmap` them over points.
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._safe import tiny


def _optional_array(x):
    return None if x is None else jnp.asarray(x)


class PointLight(eqx.Module):
    """A light at a point of world space, shining equally in every direction (no distance falloff).

    - `position`: `(3,)` world-space position.
    - `color`: `(3,)` RGB colour, white by default.
    - `intensity`: `()` scale of `color`, 1 by default.
    """

    position: Float[Array, "3"] = eqx.field(converter=jnp.asarray)
    color: Float[Array, "3"] = eqx.field(converter=jnp.asarray, default=(1.0, 1.0, 1.0))
    intensity: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=1.0)


class DirectionalLight(eqx.Module):
    """A light infinitely far away, the same direction everywhere (the sun).

    - `direction`: `(3,)` world-space direction *in which the light travels*, from the light into the
      scene (as in glTF); the direction to the light is `u_L = -direction / |direction|`.
    - `color`: `(3,)` RGB colour, white by default.
    - `intensity`: `()` scale of `color`, 1 by default.
    """

    direction: Float[Array, "3"] = eqx.field(converter=jnp.asarray)
    color: Float[Array, "3"] = eqx.field(converter=jnp.asarray, default=(1.0, 1.0, 1.0))
    intensity: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=1.0)


Light = PointLight | DirectionalLight


class Material(eqx.Module):
    """Phong reflection coefficients. Each coefficient is `()` or, per RGB channel, `(3,)`.

    - `ambient`: `Ka`, added once whatever the lights.
    - `diffuse`: `Kd`.
    - `specular`: `Ks`, or `None` (the default) for a surface with no specular term, which is then not
      computed at all.
    - `shininess`: `e_s >= 0`, given exactly when `specular` is.
    - `color`: `(3,)` RGB factor on the surface colour (vertex colour, texture), or `None` for 1.
    """

    ambient: Float[Array, "*C"] = eqx.field(converter=jnp.asarray)
    diffuse: Float[Array, "*C"] = eqx.field(converter=jnp.asarray)
    specular: Float[Array, "*C"] | None = eqx.field(converter=_optional_array, default=None)
    shininess: Float[Array, ""] | None = eqx.field(converter=_optional_array, default=None)
    color: Float[Array, "3"] | None = eqx.field(converter=_optional_array, default=None)

    def __check_init__(self):
        if (self.specular is None) != (self.shininess is None):
            raise ValueError("Material.shininess must be given exactly when Material.specular is")


def as_lights(lights: Light | Sequence[Light]) -> tuple[Light, ...]:
    """One light or a sequence of lights, as a tuple."""
    lights = (lights,) if isinstance(lights, (PointLight, DirectionalLight)) else tuple(lights)
    for i, light in enumerate(lights):
        if not isinstance(light, (PointLight, DirectionalLight)):
            raise TypeError(f"lights[{i}] must be a PointLight or a DirectionalLight, got {type(light).__name__}")
    return lights


def _check_shape(x: Array, name: str, shapes: tuple[tuple[int, ...], ...]) -> None:
    if jnp.shape(x) not in shapes:
        raise ValueError(f"{name} must have shape {' or '.join(map(str, shapes))}, got {jnp.shape(x)}")


def _check(position, normal, eye, lights, material) -> None:
    for x, name in [(position, "position"), (normal, "normal"), (eye, "eye")]:
        _check_shape(x, name, ((3,),))
    for i, light in enumerate(lights):
        field = "position" if isinstance(light, PointLight) else "direction"
        _check_shape(getattr(light, field), f"lights[{i}].{field}", ((3,),))
        _check_shape(light.color, f"lights[{i}].color", ((3,),))
        _check_shape(light.intensity, f"lights[{i}].intensity", ((),))
    for name in ["ambient", "diffuse", "specular"]:
        if getattr(material, name) is not None:
            _check_shape(getattr(material, name), f"material.{name}", ((), (3,)))
    if material.shininess is not None:
        _check_shape(material.shininess, "material.shininess", ((),))
    if material.color is not None:
        _check_shape(material.color, "material.color", ((3,),))


def clamped_pow(x: Float[ArrayLike, "*S"], e: Float[ArrayLike, "*S"]) -> Float[Array, "*S"]:
    """`x ** e` for `x` in `[0, 1]` and `e >= 0`, with `0 ** 0 = 1` and finite gradients everywhere.

    Where `x` is below the smallest normal number the value is `0 ** e` and both gradients are zero
    ("double where": the power is taken of 1 there, so no `log(0)` or `0 ** -1` reaches the gradient).
    """
    x, e = jnp.asarray(x), jnp.asarray(e)
    ok = x > tiny(x.dtype)
    power = jnp.where(ok, x, 1) ** e
    return jnp.where(ok, power, jnp.where(e == 0, 1, 0).astype(power.dtype))


# Shading runs once per pixel under vmap, so its 3-vectors become (pixels, 3) arrays. XLA on CPU
# reduces over such a size-3 axis several times slower than it adds three products, so dot
# products and normalisation are written out by component here, unstacked rather than indexed (in the
# gradient the components are then stacked, where indexing would pad each to (pixels, 3)).
def _dot(a: Float[Array, "3"], b: Float[Array, "3"]) -> Float[Array, ""]:
    (a0, a1, a2), (b0, b1, b2) = jnp.unstack(a), jnp.unstack(b)
    return a0 * b0 + a1 * b1 + a2 * b2


@jax.custom_jvp
def _unit(v: Float[Array, "3"]) -> Float[Array, "3"]:
    """`safe_normalize` for one 3-vector: `v / |v|`, and 0 with zero gradient for a (near) zero `v`."""
    n2 = _dot(v, v)
    ok = n2 > tiny(v.dtype)
    return jnp.where(ok, v * jax.lax.rsqrt(jnp.where(ok, n2, 1)), 0)


@_unit.defjvp
def _unit_jvp(primals, tangents):
    # d(v / |v|) = (dv - u <u, dv>) / |v|. Differentiating `v * rsqrt(n2)` directly forms |v|^-3,
    # which overflows float32 for |v| below about 1e-13 (inf and NaN gradients for tiny normals).
    (v,), (dv,) = primals, tangents
    n2 = _dot(v, v)
    ok = n2 > tiny(v.dtype)
    r = jax.lax.rsqrt(jnp.where(ok, n2, 1))
    u = jnp.where(ok, v * r, 0)
    return u, jnp.where(ok, (dv - u * _dot(u, dv)) * r, 0)


def _to_light(light: Light, position: Float[Array, "3"]) -> Float[Array, "3"]:
    """`u_L`: unit vector from `position` to the light (0 for a light on the point)."""
    if isinstance(light, PointLight):
        return _unit(light.position - position)
    return _unit(-light.direction)


def phong_terms(
    position: Float[Array, "3"],
    normal: Float[Array, "3"],
    eye: Float[Array, "3"],
    lights: Light | Sequence[Light],
    material: Material,
    *,
    blinn: bool = False,
) -> tuple[Float[Array, "3"], Float[Array, "3"] | None]:
    """The two factors of `phong`: `(Ia + sum Id, sum Is)`, so that `c = (Ia + sum Id) * color + sum Is`.

    Arguments as in `phong`. The specular sum is `None` when `material.specular` is. Gouraud shading
    of a textured surface interpolates these two and applies the texture per pixel.
    """
    lights = as_lights(lights)
    position, normal, eye = jnp.asarray(position), jnp.asarray(normal), jnp.asarray(eye)
    _check(position, normal, eye, lights, material)
    n = _unit(normal)
    to_eye = _unit(eye - position)  # s
    diffuse = jnp.broadcast_to(material.ambient, (3,))
    specular = None if material.specular is None else jnp.zeros((3,), diffuse.dtype)
    for light in lights:
        radiance = light.intensity * light.color
        u = _to_light(light, position)
        n_dot_u = _dot(n, u)
        diffuse = diffuse + radiance * (material.diffuse * jnp.clip(n_dot_u, 0, 1))
        if specular is not None:
            if blinn:
                cosine = _dot(n, _unit(u + to_eye))
            else:
                cosine = _dot(to_eye, 2 * n_dot_u * n - u)  # <s, t>, t = u_L reflected about n
            highlight = clamped_pow(jnp.clip(cosine, 0, 1), material.shininess)
            specular = specular + radiance * (material.specular * highlight)
    return diffuse, specular


def phong(
    position: Float[ArrayLike, "3"],
    normal: Float[ArrayLike, "3"],
    eye: Float[ArrayLike, "3"],
    lights: Light | Sequence[Light],
    material: Material,
    *,
    color: Float[ArrayLike, "3"] | None = None,
    blinn: bool = False,
) -> Float[Array, "3"]:
    """Phong (or Blinn-Phong) colour of one surface point lit in world space (module docstring).

    **Arguments:**

    - `position`: `(3,)` world-space surface point.
    - `normal`: `(3,)` world-space normal; need not be unit (it is normalised), and a zero normal
      gives no diffuse term and finite gradients.
    - `eye`: `(3,)` world-space camera position.
    - `lights`: a `PointLight` or `DirectionalLight`, or a sequence of them (possibly empty).
    - `material`: the `Material`; a `specular` of `None` computes no specular term.
    - `color`: `(3,)` RGB surface colour (a vertex colour or texture sample), `None` for white;
      multiplied by `material.color` when that is given. Keyword only.
    - `blinn`: use the Blinn-Phong half vector instead of the reflected light direction. Keyword only.

    **Returns:** `(3,)` RGB colour, not clamped. Finite, with finite gradients in every input, also
    for zero normals, a light on the surface and `shininess = 0`.
    """
    diffuse, specular = phong_terms(position, normal, eye, lights, material, blinn=blinn)
    base = jnp.ones((3,), diffuse.dtype) if color is None else jnp.asarray(color)
    if material.color is not None:
        base = base * material.color
    out = diffuse * base
    return out if specular is None else out + specular
