"""Transforms: model, view and projection matrices (OpenGL / glm conventions).

All matrices are `(4, 4)` and act on column vectors, `p' = m @ p`. World and camera space are
right-handed and the camera looks down -z. Every function is pure, jit/vmap/grad-able and follows the
dtype of its floating inputs (float32 by default, float64 when x64 is enabled).
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._safe import safe_normalize


def _float(x: ArrayLike, *others: ArrayLike) -> Array:
    """`x` as a floating array, in the result dtype of `x` and `others` (float32 for Python scalars)."""
    dtype = jnp.result_type(x, *others, jnp.float32)
    return jnp.asarray(x, dtype=dtype if jnp.issubdtype(dtype, jnp.floating) else jnp.float32)


def translate(offset: Float[ArrayLike, "3"]) -> Float[Array, "4 4"]:
    """Translation matrix by `offset` `(3,)`."""
    t = _float(offset)
    return jnp.eye(4, dtype=t.dtype).at[:3, 3].set(t)


def scale(factors: Float[ArrayLike, "3"]) -> Float[Array, "4 4"]:
    """Scaling matrix with per-axis `factors` `(3,)` (pass `jnp.full(3, s)` for a uniform scale)."""
    s = _float(factors)
    return jnp.diag(jnp.concatenate([s, jnp.ones(1, s.dtype)]))


def rotate(angle: Float[ArrayLike, ""], axis: Float[ArrayLike, "3"]) -> Float[Array, "4 4"]:
    """Rotation by `angle` radians about `axis` `(3,)` (right-hand rule, Rodrigues' formula).

    The axis is normalised; a zero axis gives the identity.
    """
    a = _float(angle, axis)
    k = safe_normalize(_float(axis, angle))
    x, y, z = k[0], k[1], k[2]
    c, s = jnp.cos(a), jnp.sin(a)
    cross = jnp.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    # Identity when the axis is zero: cross = 0 and outer = 0, so r = c I + (1 - c) I.
    zero_axis = jnp.sum(k * k) == 0
    outer = jnp.where(zero_axis, jnp.eye(3, dtype=a.dtype), jnp.outer(k, k))
    r = c * jnp.eye(3, dtype=a.dtype) + s * cross + (1 - c) * outer
    return jnp.eye(4, dtype=a.dtype).at[:3, :3].set(r)


def look_at(
    eye: Float[ArrayLike, "3"], target: Float[ArrayLike, "3"], up: Float[ArrayLike, "3"]
) -> Float[Array, "4 4"]:
    """View matrix (glm `lookAtRH`): maps `eye` to the origin and `target` onto the -z axis.

    **Arguments:**

    - `eye`: `(3,)` camera position in world space.
    - `target`: `(3,)` point the camera looks at.
    - `up`: `(3,)` approximate up direction; the camera's +y is `up` made orthogonal to the view axis.

    **Returns:** `(4, 4)` world-to-camera matrix. Degenerate input (`eye == target`, or `up` parallel to
    the view axis) gives zero rows instead of NaN.
    """
    eye, target, up = (_float(v, eye, target, up) for v in (eye, target, up))
    f = safe_normalize(target - eye)
    s = safe_normalize(jnp.cross(f, up))
    u = jnp.cross(s, f)
    rot = jnp.stack([s, u, -f])
    m = jnp.eye(4, dtype=eye.dtype).at[:3, :3].set(rot)
    return m.at[:3, 3].set(-rot @ eye)


def perspective(
    fovy: Float[ArrayLike, ""],
    aspect: Float[ArrayLike, ""],
    near: Float[ArrayLike, ""],
    far: Float[ArrayLike, ""],
) -> Float[Array, "4 4"]:
    """OpenGL perspective projection (glm `perspectiveRH_NO`).

    **Arguments:**

    - `fovy`: vertical field of view in radians.
    - `aspect`: width / height.
    - `near`, `far`: positive distances of the clipping planes; camera-space z = -near maps to NDC z = -1
      and z = -far to NDC z = +1.

    **Returns:** `(4, 4)` camera-to-clip matrix; clip w = -z_camera.
    """
    fovy, aspect, near, far = (_float(v, fovy, aspect, near, far) for v in (fovy, aspect, near, far))
    f = 1 / jnp.tan(fovy / 2)
    zero = jnp.zeros((), fovy.dtype)
    return jnp.array(
        [
            [f / aspect, zero, zero, zero],
            [zero, f, zero, zero],
            [zero, zero, (far + near) / (near - far), 2 * far * near / (near - far)],
            [zero, zero, -jnp.ones((), fovy.dtype), zero],
        ]
    )


def orthographic(
    left: Float[ArrayLike, ""],
    right: Float[ArrayLike, ""],
    bottom: Float[ArrayLike, ""],
    top: Float[ArrayLike, ""],
    near: Float[ArrayLike, ""],
    far: Float[ArrayLike, ""],
) -> Float[Array, "4 4"]:
    """OpenGL orthographic projection (glm `orthoRH_NO`): the box maps to NDC `[-1, 1]^3`, z = -near to -1."""
    args = (left, right, bottom, top, near, far)
    left, right, bottom, top, near, far = (_float(v, *args) for v in args)
    m = jnp.diag(jnp.stack([2 / (right - left), 2 / (top - bottom), -2 / (far - near), jnp.ones_like(near)]))
    t = jnp.stack([-(right + left) / (right - left), -(top + bottom) / (top - bottom), -(far + near) / (far - near)])
    return m.at[:3, 3].set(t)


def viewport(resolution: tuple[int, int], dtype=jnp.float32) -> Float[Array, "4 4"]:
    """Matrix taking NDC to window coordinates for an image of `resolution = (H, W)`.

    `x_w = (x + 1) W / 2`, `y_w = (1 - y) H / 2` (row 0 at the top, y down), `z_w = (z + 1) / 2`.
    Pixel `(r, c)` has its centre at window point `(c + 0.5, r + 0.5)`.
    """
    h, w = resolution
    return jnp.array(
        [[w / 2, 0, 0, w / 2], [0, -h / 2, 0, h / 2], [0, 0, 0.5, 0.5], [0, 0, 0, 1]], dtype=dtype
    )


def normal_matrix(m: Float[ArrayLike, "4 4"]) -> Float[Array, "3 3"]:
    """Inverse transpose of the upper-left 3x3 of `m`: the matrix that moves normals with `m`."""
    return jnp.linalg.inv(_float(m)[:3, :3]).T


def transform_points(m: Float[ArrayLike, "4 4"], points: Float[ArrayLike, "N 3"]) -> Float[Array, "N 4"]:
    """Apply `m` to 3D points `(N, 3)` taken as homogeneous `(x, y, z, 1)`; returns `(N, 4)`."""
    m = _float(m, points)
    p = _float(points, m)
    return p @ m[:, :3].T + m[None, :, 3]


def to_clip(
    points: Float[ArrayLike, "N 3"],
    model: Float[ArrayLike, "4 4"],
    view: Float[ArrayLike, "4 4"],
    projection: Float[ArrayLike, "4 4"],
) -> Float[Array, "N 4"]:
    """Object-space points `(N, 3)` through model, view and projection to clip space `(N, 4)`."""
    mvp = _float(projection, model, view, points) @ _float(view, model) @ _float(model, view)
    return transform_points(mvp, points)
