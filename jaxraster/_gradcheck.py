"""check_gradients(): forward- and reverse-mode derivatives against central finite differences, in float64.

For your own test suites: give it a function (a shader pipeline through `render`, a loss, anything
jit-able) and its arguments; it evaluates everything in float64, compares JVPs and VJPs with central
differences and raises an `AssertionError` that lists the worst entries when they disagree.

    def test_my_shader_gradients():
        def image(attributes, uniforms):
            return jr.render(my_vertex_shader, my_fragment_shader, attributes, faces, uniforms,
                             resolution=(16, 16))
        jr.check_gradients(image, attributes, uniforms)

What is compared, for every differentiated input leaf and each of its directions `t` (every coordinate
axis of a small leaf, random directions for a large one):

- `"fwd"`: every entry of `J t` (`jax.jvp`) against `(f(x + h t) - f(x - h t)) / 2h`;
- `"rev"`: `<J^T v, t>` (`jax.vjp`, random cotangents `v`) against `<v, (f(x + h t) - f(x - h t)) / 2h>`;
- with both modes, `<J^T v, t>` against `<v, J t>`, which agree to rounding when `jvp` and `vjp` agree.

An error counts relative to the *scale* of its comparison: for `"fwd"` the largest `|numeric|` entry
along that direction, for `"rev"` the sum of `|v_i numeric_i|` (the size of the terms of the dot
product); never below the finite-difference noise level `eps_64 max|f| / eps`. A comparison passes when
`|analytic - numeric| <= atol + rtol * scale`.

Finite differences are meaningless across a discontinuity, such as a pixel centre that changes
triangle. Integer and boolean leaves of `fn`'s output are treated as the discrete state of the
function: they must be identical at every finite-difference point, or the check fails and says which
perturbation changed them. Return the triangle ids alongside the image (`jaxraster.rasterize(...)
.triangle_id`) to have the check prove that visibility was held fixed.
"""

import collections
import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

MODES = ("fwd", "rev")
_TINY = float(np.finfo(np.float64).tiny)


@dataclasses.dataclass(frozen=True)
class GradientEntry:
    """One comparison of an analytic derivative with its finite-difference estimate.

    - `mode`: `"fwd"` (an entry of `J t`), `"rev"` (`<J^T v, t>`) or `"fwd=rev"` (`<J^T v, t>` against
      `<v, J t>`, no finite differences).
    - `input`: the input direction: a leaf path such as `args[1].lights[0].position[2]` (one coordinate
      axis; values are then partial derivatives) or `args[0]['uv'] (random direction 1)`.
    - `output`: the output entry, such as `out[0][3, 4, 2]`, or `<v0, out>` for a cotangent.
    - `analytic`, `numeric`: the two values (for `"fwd=rev"`, the VJP's and the JVP's);
      `abs_error = |analytic - numeric|`.
    - `rel_error`: `abs_error / scale` (see the module docstring); `tolerance = atol + rtol * scale`.
    """

    mode: str
    input: str
    output: str
    analytic: float
    numeric: float
    abs_error: float
    rel_error: float
    tolerance: float

    @property
    def failed(self) -> bool:
        return not self.abs_error <= self.tolerance  # NaN fails


@dataclasses.dataclass(frozen=True)
class DiscreteChange:
    """A finite-difference point at which an integer or boolean output leaf changed (so no comparison
    along that direction is meaningful): `count` entries of `output` changed, the first at `first`."""

    input: str
    output: str
    count: int
    first: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class GradientCheck:
    """What `check_gradients` found. `str(result)` is the report.

    - `ok`: every comparison passed and no discrete output changed.
    - `num_compared`, `num_failed`: counts of comparisons (`GradientEntry`s).
    - `max_abs_error`, `max_rel_error`: over all comparisons (NaN where a value was not finite).
    - `worst`: the worst comparisons, by `abs_error / tolerance`, worst first.
    - `discrete_changes`: perturbations that changed an integer or boolean output.
    - `input_scales`: for each differentiated input leaf, the largest `|numeric|` derivative of any
      output along any of its directions: 0 means the output does not depend on that leaf at all
      (a test that wants to exercise a gradient path can assert that it is positive). Leaves whose
      every direction changed a discrete output are left out.
    - `eps`, `rtol`, `atol`: the settings used.
    """

    ok: bool
    num_compared: int
    num_failed: int
    max_abs_error: float
    max_rel_error: float
    worst: tuple[GradientEntry, ...]
    discrete_changes: tuple[DiscreteChange, ...]
    input_scales: dict[str, float]
    eps: float
    rtol: float
    atol: float

    def report(self) -> str:
        """A readable table of the worst comparisons, the discrete changes, and inputs with no effect."""
        status = "passed" if self.ok else "FAILED"
        lines = [(
            f"check_gradients {status}: {self.num_failed} of {self.num_compared} comparisons exceed "
            f"atol + rtol * scale (float64, eps={self.eps:g}, rtol={self.rtol:g}, atol={self.atol:g}); "
            f"max rel error {self.max_rel_error:.3g}, max abs error {self.max_abs_error:.3g}"
        )]
        for change in self.discrete_changes:
            lines.append(
                f"  discrete output {change.output} changed at {change.count} entries (first {change.first}) "
                f"when perturbing {change.input}: finite differences cross a discontinuity there; use a "
                f"smaller eps or a configuration away from edges"
            )
        if self.worst:
            header = ("mode", "input", "output", "analytic", "numeric", "abs err", "rel err", "tol")
            rows = [
                (e.mode, e.input, e.output, f"{e.analytic:.9g}", f"{e.numeric:.9g}", f"{e.abs_error:.3g}",
                 f"{e.rel_error:.3g}", f"{e.tolerance:.3g}")
                for e in self.worst
            ]
            widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
            lines.append("worst comparisons (rel err = abs err / scale):")
            for row in [header, *rows]:
                lines.append("  " + "  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip())
        unused = [name for name, scale in self.input_scales.items() if scale == 0]
        if unused:
            lines.append("inputs the output does not depend on (every derivative 0): " + ", ".join(unused))
        if not self.ok and not self.discrete_changes:
            lines.append(
                "hint: a few entries with a very large |numeric| and a small |analytic| usually mean that the "
                "perturbation moved an edge across a pixel centre; return the triangle ids from fn as an "
                "integer output to have that detected"
            )
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.report()


def _is_float(x: Any) -> bool:
    if isinstance(x, (bool, int, complex)):
        return False
    if isinstance(x, float):
        return True
    dtype = getattr(x, "dtype", None)
    return dtype is not None and jnp.issubdtype(dtype, jnp.floating)


def _to_float64(x: Any) -> Any:
    if _is_float(x):
        return jnp.asarray(x, jnp.float64)
    if getattr(x, "dtype", None) is not None and jnp.issubdtype(x.dtype, jnp.complexfloating):
        return jnp.asarray(x, jnp.complex128)
    return x


def _index_label(flat: int, shape: tuple[int, ...]) -> str:
    if not shape:
        return ""
    return "[" + ", ".join(str(int(i)) for i in np.unravel_index(flat, shape)) + "]"


class _Direction:
    """A tangent along one input leaf: either one coordinate axis or a random direction."""

    def __init__(self, leaf: int, label: str, tangent: np.ndarray, unit: float):
        self.leaf, self.label, self.tangent, self.unit = leaf, label, tangent, unit


def check_gradients(
    fn: Callable[..., Any],
    *args: Any,
    argnums: int | Sequence[int] | None = None,
    mode: str | Sequence[str] = MODES,
    eps: float = 1e-6,
    rtol: float = 1e-6,
    atol: float = 0.0,
    directions: int = 2,
    max_exhaustive: int = 4,
    seed: int = 0,
    worst: int = 10,
    compiler_options: dict | None = None,
    throw: bool = True,
) -> GradientCheck:
    """Check `jax.jvp` and `jax.vjp` of `fn(*args)` against central finite differences, in float64.

    Runs inside `jax.enable_x64(True)`: every floating leaf of `args` is cast to float64 first (integer,
    boolean and non-array leaves are passed through unchanged), so a float32 pipeline is checked at
    float64 precision. Arrays that `fn` closes over keep their dtype; a floating output that is not
    float64 raises a `TypeError`, since float32 finite differences cannot meet a tight tolerance.

    **Arguments:**

    - `fn`: a function of `args` returning a pytree of arrays. Floating leaves are differentiated;
      integer and boolean leaves (triangle ids, masks) must not change under the perturbations
      (module docstring). `fn` is traced with `jax.jit`: no side effects, no Python control flow on
      values.
    - `*args`: its arguments, any pytrees (`Uniforms`, dicts of attributes, equinox modules...).
    - `argnums`: which arguments to differentiate (every floating leaf in them); all by default. To
      hold some leaves of an argument fixed, close over them in `fn` instead. Keyword only.
    - `mode`: `"fwd"`, `"rev"` or both (default). Keyword only.
    - `eps`: relative finite-difference step: entry `x_i` moves by `eps * max(1, |x_i|)` times the
      direction's (standard normal) component. Keyword only.
    - `rtol`, `atol`: tolerances, `|analytic - numeric| <= atol + rtol * scale`; with `atol = 0` (the
      default) `rtol` is the largest allowed error relative to each comparison's scale. Keyword only.
    - `directions`: random directions per input leaf larger than `max_exhaustive` entries, and the
      number of random cotangents in `"rev"` mode. Keyword only.
    - `max_exhaustive`: leaves with at most this many entries (scalars, 3-vectors...) are perturbed
      along every coordinate axis, so every partial derivative is checked on its own. Keyword only.
    - `seed`: seed of the random directions and cotangents (numpy). Keyword only.
    - `worst`: how many of the worst comparisons the result (and report) keeps. Keyword only.
    - `compiler_options`: passed to `jax.jit`, e.g. `{"xla_backend_optimization_level": 0}` to compile
      a large pipeline faster in a test. Keyword only.
    - `throw`: raise an `AssertionError` carrying the report if the check fails (default); otherwise
      just return the result. Keyword only.

    **Returns:** a `GradientCheck`; `str()` of it is the report (also the message of the error).

    Cost: one compilation each of `jax.jvp` and `jax.vjp` of `fn` (of `fn` itself instead of the JVP
    with `mode="rev"`), then three evaluations per direction. The compiled programs are kept for the
    last few functions checked: checking the same `fn` again with arguments of the same shapes and
    dtypes (a parametrized test, new values) does not compile again.
    """
    modes = (mode,) if isinstance(mode, str) else tuple(mode)
    if not modes or any(m not in MODES for m in modes):
        raise ValueError(f"mode must be 'fwd', 'rev' or a sequence of them, got {mode!r}")
    if not eps > 0 or not rtol >= 0 or not atol >= 0:
        raise ValueError(f"need eps > 0, rtol >= 0 and atol >= 0, got eps={eps}, rtol={rtol}, atol={atol}")
    if directions < 1 or max_exhaustive < 0:
        raise ValueError(f"need directions >= 1 and max_exhaustive >= 0, got {directions}, {max_exhaustive}")
    if argnums is None:
        argnums = tuple(range(len(args)))
    elif isinstance(argnums, int):
        argnums = (argnums,)
    argnums = tuple(argnums)
    if any(not 0 <= i < len(args) for i in argnums):
        raise ValueError(f"argnums {argnums} out of range for {len(args)} positional arguments")
    with jax.enable_x64(True):
        return _check(fn, args, argnums, modes, float(eps), float(rtol), float(atol), directions, max_exhaustive,
                      seed, worst, compiler_options, throw)


# Compiled programs of recent checks, so that checking one function at several points (same shapes,
# new values) compiles once: keyed by the function, the argument structure and its non-array leaves.
_PROGRAMS: collections.OrderedDict = collections.OrderedDict()
_MAX_PROGRAMS = 8


class _Programs:
    """jit-compiled value, JVP and VJP of `fn` as functions of its array leaves."""

    def __init__(self, fn, treedef, static, array_index, diff_index, compiler_options):
        self.out_info = {}  # input signature -> output labels and shapes, recorded when traced

        def flat_fn(arrays, diff):
            full = list(static)
            for i, value in zip(array_index, arrays):
                full[i] = value
            for i, value in zip(diff_index, diff):
                full[i] = value
            out = fn(*jax.tree.unflatten(treedef, full))
            floats, discrete, info = [], [], {"floats": [], "discrete": []}
            for path, leaf in jax.tree_util.tree_flatten_with_path(out)[0]:
                leaf = jnp.asarray(leaf)
                label = "out" + jax.tree_util.keystr(path)
                if jnp.issubdtype(leaf.dtype, jnp.floating):
                    if leaf.dtype != jnp.float64:
                        raise TypeError(
                            f"check_gradients: output {label} is {leaf.dtype} although every floating argument "
                            f"is float64; fn casts, or computes from closed-over arrays of lower precision"
                        )
                    floats.append(leaf.reshape(-1))
                    info["floats"].append((label, leaf.shape))
                elif jnp.issubdtype(leaf.dtype, jnp.complexfloating):
                    raise TypeError(f"check_gradients: complex output {label} is not supported")
                else:
                    discrete.append(leaf)
                    info["discrete"].append(label)
            if not floats:
                raise ValueError("check_gradients: fn returned no floating array to differentiate")
            self.out_info[_signature(arrays, diff)] = info
            return jnp.concatenate(floats), tuple(discrete)

        jit = lambda f: jax.jit(f, compiler_options=compiler_options)
        self.jvp = jit(lambda a, x, t: jax.jvp(lambda x: flat_fn(a, x), (x,), (t,), has_aux=True))
        self.vjp = jit(lambda a, x, v: jax.vjp(lambda x: flat_fn(a, x), x, has_aux=True)[1](v)[0])
        self.value = jit(flat_fn)


def _signature(*trees) -> tuple:
    return tuple((tuple(x.shape), str(x.dtype)) for x in jax.tree.leaves(trees))


def _programs(fn, treedef, static, array_index, diff_index, compiler_options) -> _Programs:
    try:
        key = (fn, treedef, tuple(static), tuple(array_index), tuple(diff_index),
               None if compiler_options is None else tuple(sorted(compiler_options.items())))
        hash(key)
    except TypeError:  # unhashable function or static leaf: no reuse
        return _Programs(fn, treedef, static, array_index, diff_index, compiler_options)
    if key not in _PROGRAMS:
        _PROGRAMS[key] = _Programs(fn, treedef, static, array_index, diff_index, compiler_options)
        while len(_PROGRAMS) > _MAX_PROGRAMS:
            _PROGRAMS.popitem(last=False)
    _PROGRAMS.move_to_end(key)
    return _PROGRAMS[key]


def _check(fn, args, argnums, modes, eps, rtol, atol, directions, max_exhaustive, seed, worst,
           compiler_options, throw) -> GradientCheck:
    args = jax.tree.map(_to_float64, tuple(args))
    leaves_with_paths, treedef = jax.tree_util.tree_flatten_with_path(args)
    is_array = lambda leaf: isinstance(leaf, (jax.Array, np.ndarray, np.generic))
    diff_index, diff_labels, array_index, static = [], [], [], []
    for i, (path, leaf) in enumerate(leaves_with_paths):
        if path[0].idx in argnums and _is_float(leaf):
            diff_index.append(i)
            diff_labels.append("args" + jax.tree_util.keystr(path))
            static.append(None)
        elif is_array(leaf):
            array_index.append(i)
            static.append(None)
        else:
            static.append(leaf)
    if not diff_index:
        raise ValueError(f"no floating array to differentiate in the arguments {argnums}")
    leaves = [leaf for _, leaf in leaves_with_paths]
    x0 = [leaves[i] for i in diff_index]
    arrays = [jnp.asarray(leaves[i]) for i in array_index]
    programs = _programs(fn, treedef, static, array_index, diff_index, compiler_options)
    jvp = lambda x, t: programs.jvp(arrays, x, t)
    vjp = lambda x, v: programs.vjp(arrays, x, v)
    primal = lambda x: programs.value(arrays, x)
    zeros = [jnp.zeros_like(x) for x in x0]

    def evaluate(x):  # the finite-difference points: through the jvp program when there is one
        if "fwd" in modes:
            y, _, aux = jvp(x, zeros)
        else:
            y, aux = primal(x)
        return np.asarray(y), [np.asarray(a) for a in aux]

    y0, aux0 = evaluate(x0)
    out_info = programs.out_info[_signature(arrays, x0)]
    if not np.all(np.isfinite(y0)):
        bad = int(np.flatnonzero(~np.isfinite(y0))[0])
        raise AssertionError(f"check_gradients: fn's output is not finite at the given point "
                             f"({_out_label(out_info, bad)})")
    # Finite differences cannot resolve derivatives below this (rounding of f over the step); never 0.
    noise = max(float(np.finfo(np.float64).eps * np.max(np.abs(y0), initial=0.0) / eps), _TINY)

    rng = np.random.default_rng(seed)
    dirs = []
    for leaf, (x, label) in enumerate(zip(x0, diff_labels)):
        x = np.asarray(x)
        size_scale = np.maximum(1.0, np.abs(x))
        if x.size <= max_exhaustive:
            for i in range(x.size):
                t = np.zeros(x.shape)
                t.flat[i] = size_scale.flat[i]
                dirs.append(_Direction(leaf, label + _index_label(i, x.shape), t, float(size_scale.flat[i])))
        else:
            for k in range(directions):
                tangent = rng.normal(size=x.shape) * size_scale
                dirs.append(_Direction(leaf, f"{label} (random direction {k})", tangent, 1.0))
    cotangents = [rng.normal(size=y0.shape) for _ in range(directions)] if "rev" in modes else []
    pullbacks = [[np.asarray(g) for g in vjp(x0, jnp.asarray(v))] for v in cotangents]

    entries, changes = [], []
    input_scales = dict.fromkeys(diff_labels, 0.0)
    compared = set()  # leaves with at least one direction free of discrete changes
    for d in dirs:
        tangent = [jnp.zeros_like(x) if i != d.leaf else jnp.asarray(d.tangent) for i, x in enumerate(x0)]
        y_plus, aux_plus = evaluate([x + eps * t for x, t in zip(x0, tangent)])
        y_minus, aux_minus = evaluate([x - eps * t for x, t in zip(x0, tangent)])
        changed = False
        for label, base, plus, minus in zip(out_info["discrete"], aux0, aux_plus, aux_minus):
            diff = (plus != base) | (minus != base)
            if diff.any():
                first = tuple(int(i) for i in np.argwhere(diff)[0])
                changes.append(DiscreteChange(d.label, label, int(diff.sum()), first))
                changed = True
        if changed:
            continue
        numeric = (y_plus - y_minus) / (2 * eps)
        compared.add(diff_labels[d.leaf])
        input_scales[diff_labels[d.leaf]] = max(input_scales[diff_labels[d.leaf]],
                                                float(np.max(np.abs(numeric), initial=0.0)) / d.unit)
        jt = None
        if "fwd" in modes:
            jt = np.asarray(jvp(x0, tangent)[1])
            entries.extend(_fwd_entries(d, jt, numeric, noise, rtol, atol, out_info, worst))
        for k, (v, g) in enumerate(zip(cotangents, pullbacks)):
            analytic = float(np.sum(g[d.leaf] * d.tangent))
            terms = v * numeric
            entries.append(_entry("rev", d, f"<v{k}, out>", analytic, float(np.sum(terms)),
                                  max(float(np.sum(np.abs(terms))), noise * float(np.sum(np.abs(v)))), rtol, atol))
            if jt is not None:
                terms = v * jt
                entries.append(_entry("fwd=rev", d, f"<v{k}, out>", analytic, float(np.sum(terms)),
                                      max(float(np.sum(np.abs(terms))), _TINY), rtol, atol))
    num_compared = sum(e[1] for e in entries)
    kept = [e[0] for e in entries]
    failed = sum(e[2] for e in entries)
    kept.sort(key=_badness, reverse=True)
    result = GradientCheck(
        ok=failed == 0 and not changes,
        num_compared=num_compared,
        num_failed=failed,
        max_abs_error=_nanmax([e[3] for e in entries]),
        max_rel_error=_nanmax([e[4] for e in entries]),
        worst=tuple(kept[:worst]),
        discrete_changes=tuple(changes),
        input_scales={name: scale for name, scale in input_scales.items() if name in compared},
        eps=eps,
        rtol=rtol,
        atol=atol,
    )
    if throw and not result.ok:
        raise AssertionError(result.report())
    return result


def _nanmax(values: list[float]) -> float:
    if not values:
        return 0.0
    return math.nan if any(math.isnan(v) for v in values) else max(values)


def _badness(entry: GradientEntry) -> float:
    if not math.isfinite(entry.abs_error):
        return math.inf
    return entry.abs_error / entry.tolerance if entry.tolerance > 0 else (math.inf if entry.abs_error else 0.0)


def _out_label(out_info: dict, flat: int) -> str:
    for label, shape in out_info["floats"]:
        size = math.prod(shape)
        if flat < size:
            return label + _index_label(flat, shape)
        flat -= size
    raise IndexError(flat)


def _entry(mode, d: _Direction, output, analytic, numeric, scale, rtol, atol):
    """`(GradientEntry, count 1, failed, abs_error, rel_error)` for one scalar comparison."""
    abs_error = abs(analytic - numeric) if math.isfinite(analytic) and math.isfinite(numeric) else math.nan
    e = GradientEntry(mode, d.label, output, analytic / d.unit, numeric / d.unit, abs_error / d.unit,
                      abs_error / scale, (atol + rtol * scale) / d.unit)
    return e, 1, int(e.failed), e.abs_error, e.rel_error


def _fwd_entries(d: _Direction, jt, numeric, noise, rtol, atol, out_info, worst):
    """The comparisons of `J t` with the finite differences along one direction: one summary tuple per
    kept (worst) entry, carrying the counts of the whole direction in its first tuple."""
    scale = max(float(np.max(np.abs(numeric), initial=0.0)), noise)
    tol = atol + rtol * scale
    finite = np.isfinite(jt) & np.isfinite(numeric)
    err = np.where(finite, np.abs(jt - numeric), np.inf)
    failed = int(np.sum(~(err <= tol)))
    order = np.argsort(-err, kind="stable")[: max(worst, 1)]
    out = []
    for rank, i in enumerate(order):
        abs_error = float(err[i]) if finite[i] else math.nan
        e = GradientEntry("fwd", d.label, _out_label(out_info, int(i)), float(jt[i]) / d.unit,
                          float(numeric[i]) / d.unit, abs_error / d.unit, abs_error / scale, tol / d.unit)
        if rank == 0:
            out.append((e, int(jt.size), failed, e.abs_error, e.rel_error))
        else:
            out.append((e, 0, 0, e.abs_error, e.rel_error))
    return out
