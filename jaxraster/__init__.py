"""jaxraster: a differentiable triangle rasterizer in JAX with exact GPU coverage rules."""

import importlib.metadata

from ._gradcheck import (
    GradientCheck as GradientCheck,
    GradientEntry as GradientEntry,
    check_gradients as check_gradients,
)
from ._checks import set_input_checks as set_input_checks
from ._fit import ImageResiduals as ImageResiduals, Renderer as Renderer, renderer as renderer
from ._interpolate import interpolate as interpolate
from ._mesh import Mesh as Mesh, load_mesh as load_mesh, vertex_normals as vertex_normals
from ._rasterize import Fragments as Fragments, rasterize as rasterize
from ._render import Uniforms as Uniforms, phong_shaders as phong_shaders, render as render
from ._safe import safe_div as safe_div, safe_normalize as safe_normalize, stable_mul as stable_mul
from ._safe import safe_norm as safe_norm, safe_sqrt as safe_sqrt
from ._soft import (
    Layers as Layers,
    SoftRaster as SoftRaster,
    blend_layers as blend_layers,
    rasterize_layers as rasterize_layers,
)
from ._segments import draw_segments as draw_segments, wireframe as wireframe
from ._shading import (
    DirectionalLight as DirectionalLight,
    Material as Material,
    PointLight as PointLight,
    clamped_pow as clamped_pow,
    phong as phong,
)
from ._texture import sample_texture as sample_texture
from ._xla import reuse_freed_memory as reuse_freed_memory
from ._transforms import (
    look_at as look_at,
    normal_matrix as normal_matrix,
    orthographic as orthographic,
    perspective as perspective,
    rotate as rotate,
    scale as scale,
    to_clip as to_clip,
    transform_points as transform_points,
    translate as translate,
    viewport as viewport,
)

__version__ = importlib.metadata.version("jaxraster")
