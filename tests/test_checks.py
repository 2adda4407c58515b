"""`set_input_checks("nan")`: bad input marks every output instead of raising, no program calls the
host, and compiled programs go into JAX's persistent cache; good input renders as in `"raise"` mode."""

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxraster as jr
from jaxraster import _checks, _soft, _visibility
from jaxraster._rasterize import rasterize_reference

RES = (10, 12)
TRI = np.array([[-0.5, -0.5, 0, 1], [0.5, -0.5, 0, 1], [0, 0.5, 0, 1]], np.float32)
FACES = np.array([[0, 1, 2]], np.int32)
NAN_TRI = TRI.copy()
NAN_TRI[1, 0] = np.nan
CROSSING = np.concatenate([TRI[:2], [[0, 0.5, -2, -1]]]).astype(np.float32)  # one vertex behind the camera


@pytest.fixture
def nan_checks():
    previous = jr.set_input_checks("nan")
    yield
    jr.set_input_checks(previous)


def _all_marked(tree):
    """Every float NaN and every integer its dtype's maximum, in every array of `tree`."""
    leaves = [np.asarray(a) for a in jax.tree.leaves(tree)]
    assert leaves
    for a in leaves:
        if np.issubdtype(a.dtype, np.floating):
            assert np.isnan(a).all()
        else:
            assert (a == np.iinfo(a.dtype).max).all()


def _flat(v, u):
    return jnp.ones(3)  # reads no varying: only the marking makes its image NaN


def _vertex(attributes, u):
    return attributes, attributes


BAD_CALLS = {  # case: (the error's message in "raise" mode, the call)
    "nan positions": ("pos_clip contains NaN", lambda: jr.rasterize(NAN_TRI, FACES, resolution=RES)),
    "inf positions, jit": (
        "pos_clip contains NaN or inf",
        lambda: jax.jit(lambda p: jr.rasterize(p, FACES, resolution=RES))(np.where(np.isnan(NAN_TRI), np.inf, TRI)),
    ),
    "faces out of range": (
        "faces has vertex indices outside",
        lambda: jr.rasterize(TRI, np.array([[0, 1, 3]]), resolution=RES),
    ),
    "clip=False, a triangle needs clipping": (
        "needs clipping",
        lambda: jr.rasterize(CROSSING, FACES, resolution=RES, clip=False),
    ),
    "reference, nan positions": ("pos_clip contains NaN", lambda: rasterize_reference(NAN_TRI, FACES, resolution=RES)),
    "layers, sigma <= 0": (
        "sigma must be positive",
        lambda: jr.rasterize_layers(TRI, FACES, resolution=RES, layers=2, sigma=-1.0),
    ),
    "render, flat shader": (
        "contains NaN or inf",
        lambda: jr.render(_vertex, _flat, jnp.asarray(NAN_TRI), FACES, None, resolution=RES),
    ),
    "wireframe, nan positions": ("contains NaN or inf", lambda: jr.wireframe(NAN_TRI, FACES, resolution=RES)),
    "segments out of range": (
        "p0 and p1 coordinates must lie",
        lambda: jr.draw_segments(np.array([[0, 0]]), np.array([[2**29, 1]]), np.ones((1, 3)), np.ones((1, 3)),
                                 resolution=RES),
    ),
}


@pytest.mark.parametrize("case", list(BAD_CALLS))
def test_bad_input_raises_by_default_and_marks_every_output_in_nan_mode(case):
    message, call = BAD_CALLS[case]
    with pytest.raises(Exception, match=message):
        jax.block_until_ready(call())
    previous = jr.set_input_checks("nan")
    try:
        out = call()
    finally:
        jr.set_input_checks(previous)
    _all_marked(out)


GOOD_CALLS = {
    "rasterize": lambda: jr.rasterize(TRI, FACES, resolution=RES),
    "rasterize, clip=False": lambda: jr.rasterize(TRI, FACES, resolution=RES, clip=False),
    "clipped": lambda: jr.rasterize(CROSSING, FACES, resolution=RES),
    "layers": lambda: jr.rasterize_layers(np.concatenate([TRI, TRI * 1.1]), np.array([[0, 1, 2], [3, 4, 5]]),
                                          resolution=RES, layers=2, sigma=0.5),
    "render": lambda: jr.render(_vertex, lambda v, u: v[:3], jnp.asarray(TRI), FACES, None, resolution=RES),
    "wireframe": lambda: jr.wireframe(TRI, FACES, resolution=RES),
}


@pytest.mark.parametrize("case", list(GOOD_CALLS))
def test_good_input_renders_the_same_in_both_modes(case, nan_checks):
    got = GOOD_CALLS[case]()
    jr.set_input_checks("raise")
    want = GOOD_CALLS[case]()
    assert any(np.asarray(a).any() for a in jax.tree.leaves(want))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(a, b)


def test_the_mode_is_read_per_trace():
    """The same shapes, traced once per mode: raise, mark, raise again."""
    call = lambda: jax.block_until_ready(jr.rasterize(NAN_TRI, FACES, resolution=(9, 7)))
    with pytest.raises(Exception, match="pos_clip contains NaN or inf"):
        call()
    previous = jr.set_input_checks("nan")
    try:
        _all_marked(call())
    finally:
        jr.set_input_checks(previous)
    with pytest.raises(Exception, match="pos_clip contains NaN or inf"):
        call()


def test_nan_mode_programs_have_no_host_callback(nan_checks):
    def lowered():  # a new function each time: JAX would reuse a jitted function's trace
        soft = jr.SoftRaster(2, 1e-3, 0.5)
        f = lambda p: jr.render(_vertex, lambda v, u: v[:3], p, FACES, None, resolution=RES, soft=soft)
        return jax.jit(f).lower(TRI).as_text()

    text_nan = lowered()
    jr.set_input_checks("raise")
    text_raise = lowered()
    assert "callback" in text_raise
    assert "callback" not in text_nan


def test_unknown_mode_is_refused():
    with pytest.raises(ValueError, match="mode must be one of"):
        jr.set_input_checks("off")


@pytest.mark.parametrize("layers", [False, True])
def test_more_jobs_than_the_limit_raise_or_mark(monkeypatch, layers):
    """With the per-frame job limit lowered to 5 (`_MAX_JOBS`, read when tracing), a frame of more jobs
    raises by default and is marked in `"nan"` mode; a frame of one job renders as without the limit."""
    block = max(2 * RES[0] * RES[1], _visibility._BLOCK[0])
    monkeypatch.setattr(_visibility, "_MAX_JOBS", 4 * block + 5)
    big = TRI * np.array([2, 2, 1, 1], np.float32)  # covers most of the image: more than 5 jobs of 4 x 8
    small = TRI * np.array([0.3, 0.3, 1, 1], np.float32)  # a box of 2 x 2 pixels: one job
    if layers:
        layered = _checks.checked_jit(_soft._rasterize_layers.__wrapped__)  # traced afresh: reads the limit
        fn = lambda p: layered(p, FACES, RES, 2, None, False, True).fragments
    else:
        flat = _checks.checked_jit(jr.rasterize.__wrapped__)  # traced afresh: reads the limit
        fn = lambda p: flat(p, FACES, resolution=RES)
    want = jr.rasterize(small, FACES, resolution=RES).triangle_id
    assert (np.asarray(want) == 0).any()
    np.testing.assert_array_equal(fn(small).triangle_id[0] if layers else fn(small).triangle_id, want)
    with pytest.raises(Exception, match="more than 2\\^31 rasterization jobs"):
        jax.block_until_ready(fn(big))
    previous = jr.set_input_checks("nan")
    try:
        _all_marked(fn(big))
        np.testing.assert_array_equal(fn(small).triangle_id[0] if layers else fn(small).triangle_id, want)
    finally:
        jr.set_input_checks(previous)


_CACHED_RUN = """
import json, os, sys
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
import jaxraster as jr
hits = []
jax.monitoring.register_event_listener(lambda event, **kw: hits.append(event) if event.endswith("cache_hits") else None)
jr.set_input_checks(sys.argv[2])
pos = jax.numpy.array({tri})
f = jax.jit(lambda p: jr.rasterize(p, jax.numpy.array([[0, 1, 2]]), resolution=(6, 5)).depth)
jax.block_until_ready(f(pos))
print(json.dumps({{"hits": len(hits), "files": sorted(os.listdir(sys.argv[1]))}}))
"""


def test_nan_mode_programs_load_from_the_persistent_cache(tmp_path):
    """A process in `"nan"` mode writes its program to JAX's cache and the next one loads it; in
    `"raise"` mode the host callback keeps it out."""
    script = _CACHED_RUN.format(tri=TRI.tolist())

    def run(mode, cache):
        cache.mkdir(exist_ok=True)
        done = subprocess.run([sys.executable, "-c", script, str(cache), mode], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr[-2000:]
        return json.loads(done.stdout.strip().splitlines()[-1])

    assert not any("rasterize" in name or "lambda" in name for name in run("raise", tmp_path / "raise")["files"])
    first = run("nan", tmp_path / "nan")
    assert any("lambda" in name for name in first["files"]), first
    second = run("nan", tmp_path / "nan")
    assert second["hits"] >= 1 and second["files"] == first["files"]
