"""Our OpenGL rasteriser: one pass per eye gives RGB, exact z-depth and instance ids.

The fragment shader writes three render targets at once, single-sampled at pixel centres:
colour (sRGB 8-bit), z-depth in metres (R32F, ``1 / gl_FragCoord.w``, i.e. the perspective-
correct camera-space z, no depth-buffer linearisation) and the instance id (R16UI). With
``antialias`` a second, 4x multisampled colour-only pass replaces the colour (depth and ids
stay single-sampled, so they remain exact).

The projection is built from the OpenCV K directly: pixel (u, v) is sampled at (u, v) in
OpenCV coordinates, and image row 0 is framebuffer row 0, so reads need no flip. Meshes whose
USD ``doubleSided`` is authored false (the writer's closed, outward-wound solids) have their back
faces culled in every pass; all others are drawn two-sided, as before.

Shading (``SURFACE_FRAG``), in linear light, for UsdPreviewSurface materials and UsdLux lights:
- base lobe: Lambert diffuse ``albedo (1 - metallic) / pi`` plus a GGX specular lobe (Schlick
  Fresnel with F0 from the material's ``ior``, or the albedo for metals; Smith-Schlick G);
- wet clear coat: a second GGX lobe of weight ``clearcoat`` and roughness
  ``clearcoatRoughness`` (same F0) on top, the base attenuated by ``1 - clearcoat F``;
- lights: radiance ``intensity * 2^exposure * colour / d^2`` from point and sphere lights, times
  the ShapingAPI cone (a smoothstep over ``coneSoftness`` of the cone half-angle) and the
  off-axis ``cos^focus`` falloff; distant lights; a dome light as ambient ``albedo * L``;
- procedural tissue detail (materials with :attr:`DrawMaterial.procedural`, their own program):
  two fetches of band-limited noise volumes (tiling 3D textures whose channels each sum the
  octaves they need, :data:`COARSE_BANDS`, :data:`FINE_BANDS`; trilinear-mipmapped, so bands
  finer than a pixel fade out instead of aliasing) in the object's own metres give albedo
  mottling, vessel networks and lobules, and from the same fields a height whose screen-space
  derivatives bump the normal (base and coat lobes: the wet highlight breaks into sparkles); a
  subsurface term (wrap lighting on the unbumped normal, tinted) takes ``scatter`` of the
  diffuse. Depth and ids never depend on any of it;
- pooled fluid (meshes with a ``film`` weight, :mod:`surgical3d.assets.fluids`): where the weight
  is 1 the fluid's body colour covers ``film_color``'s opacity of the albedo, the relief is
  levelled out and a smooth clear coat (roughness 0.05, full weight) replaces the material's;
  colour only, like the rest;
- the camera head: the colour is multiplied by a per-channel ``exposure`` (auto-exposure gain
  times white balance, :func:`surgical3d.synth.render.auto_exposure_gain`) before the sRGB
  encoding and its clipping; a linear float pass at low resolution is the meter.
"""

from __future__ import annotations

import atexit
import ctypes
import logging
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

MAX_LIGHTS = 8

VERT = """#version 330 core
layout(location = 0) in vec3 position;
layout(location = 1) in vec3 normal;
layout(location = 2) in vec2 texcoord;
layout(location = 3) in float film_w;
uniform mat4 M;
uniform mat3 N;
uniform mat4 P;
uniform mat4 V;
uniform float obj_scale;  // metres per object unit (the model matrix's scale)
out vec3 w_pos;
out vec3 w_nrm;
out vec2 uv;
out vec3 o_pos;  // object-space position in metres: the procedural detail sticks to the object
out float film;  // pooled fluid over the surface, 0 (dry) to 1
invariant gl_Position;  // the depth pre-pass and the shading pass must agree bit for bit
void main() {
    vec4 p = M * vec4(position, 1.0);
    w_pos = p.xyz;
    w_nrm = N * normal;
    uv = texcoord;
    o_pos = position * obj_scale;
    film = film_w;
    gl_Position = P * (V * p);
}
"""

SURFACE_FRAG = """#version 330 core
in vec3 w_pos;
in vec3 w_nrm;
in vec2 uv;
in vec3 o_pos;
in float film;
uniform vec3 cam_pos;
uniform vec3 base_color;
uniform int has_texture;
uniform sampler2D albedo_tex;
uniform float roughness;
uniform float metallic;
uniform float f0;
uniform float coat;
uniform float coat_roughness;
uniform vec3 ambient;
uniform int n_lights;
uniform vec3 light_pos[MAX_LIGHTS];
uniform vec3 light_dir[MAX_LIGHTS];
uniform vec3 light_rad[MAX_LIGHTS];
uniform vec4 light_shape[MAX_LIGHTS];  // cos outer, cos inner, focus, kind (0 local, 1 distant)
uniform uint instance_id;
uniform sampler3D noise_coarse;  // band-summed noise, 4 independent channels, tiling (COARSE_BANDS)
uniform sampler3D noise_fine;    // the same for the fine bands (FINE_BANDS)
uniform vec3 detail;          // strengths: mottling, vessels, lobules
uniform vec2 relief;          // macro and micro relief heights, metres
uniform vec2 scatter;         // subsurface weight, wrap
uniform vec3 vessel_rgb;
uniform vec3 scatter_rgb;
uniform vec3 detail_offset;   // metres: a different patch of the noise per instance
uniform vec4 film_color;      // pooled fluid: linear body colour, opacity (0: clear)
uniform vec3 exposure;        // the camera head: gain times white balance, per channel
uniform int linear_out;       // 1: write linear float colour (the auto-exposure meter)
layout(location = 0) out vec4 out_rgb;
layout(location = 1) out float out_depth;
layout(location = 2) out uint out_id;

const float PI = 3.14159265358979;

float ggx(float nh, float a) {
    float a2 = a * a;
    float d = nh * nh * (a2 - 1.0) + 1.0;
    return a2 / (PI * d * d);
}

// Smith-Schlick G over the microfacet denominator 4 nv nl, the nv and nl cancelled: one division
// instead of three per lobe (the same values to rounding).
float vis(float nv, float nl, float r) {
    float k = (r + 1.0) * (r + 1.0) / 8.0;
    return 0.25 / ((nv * (1.0 - k) + k) * (nl * (1.0 - k) + k));
}

float pow5(float x) {
    float x2 = x * x;
    return x2 * x2 * x;
}

vec3 to_srgb(vec3 c) {
    // The sRGB curve 1.055 c^(1/2.4) - 0.055 as a quintic in sqrt(c), within 0.41 / 255 of it
    // (below the 8-bit step): pow costs a log and an exp per channel on llvmpipe.
    c = clamp(c, 0.0, 1.0);
    vec3 s = sqrt(c);
    vec3 p = ((((0.27406579 * s - 0.94266224) * s + 1.3318565) * s - 1.08218248) * s + 1.45528591) * s - 0.03620703;
    return mix(c * 12.92, p, step(vec3(0.0031308), c));
}

// The volumes' channels with their band weights restored (std = gain / 3; see COARSE_BANDS) at
// ``p`` in tiles; trilinear mipmapping fades the bands finer than a pixel.
const vec4 COARSE_GAIN = vec4(COARSE_GAINS);
const vec4 FINE_GAIN = vec4(FINE_GAINS);
const float MESO = 0.3;
vec4 coarse(vec3 p) { return (texture(noise_coarse, p) * 2.0 - 1.0) * COARSE_GAIN; }
vec4 fine(vec3 p) { return (texture(noise_fine, p) * 2.0 - 1.0) * FINE_GAIN; }

// A line where the field ``f`` crosses 0, ``w`` wide (in f units), widened to a pixel and faded
// by as much when thinner, so distant vessels neither alias nor vanish abruptly.
float ridge(float f, float w) {
    float ww = max(w, fwidth(f));
    return (w / ww) * (1.0 - smoothstep(0.0, ww, abs(f)));
}

const mat3 ROT1 = mat3(0.80, 0.36, -0.48, -0.60, 0.48, -0.64, 0.0, 0.80, 0.60);
const mat3 ROT2 = mat3(0.36, -0.48, 0.80, 0.48, 0.84, 0.24, -0.80, 0.24, 0.55);

void main() {
    vec3 albedo = base_color;
    if (has_texture == 1) albedo *= texture(albedo_tex, uv).rgb;
    // Pooled fluid (0 dry, 1 under a pool): a level surface (no relief shows through), its
    // body colour over the tissue's below (blood; irrigation is clear), a smooth coat of its own.
    float wet = clamp(film, 0.0, 1.0);
    vec3 v = normalize(cam_pos - w_pos);
    vec3 ng = normalize(w_nrm);
    if (dot(ng, v) < 0.0) ng = -ng;  // two-sided: sheets are lit from the side they are seen
    vec3 n = ng;
    float sw = 0.0;
    float wrap = 0.0;
#if DETAIL  // the program of procedural materials (llvmpipe runs both sides of a branch)
    {
        // Two fetches in object metres: the coarse volume in tiles of 40 mm (bands of 10, 3.3 and
        // 1.25 mm), the fine one in tiles of 5 mm (1.25, 0.42, 0.16 mm), turned against it so no
        // lattice lines up. Tiles per metre not whole numbers, so that offsets of whole metres
        // do not land on the same pattern.
        vec3 q = o_pos + detail_offset;
        vec4 A = coarse(q * 24.7);
        vec4 F = fine(ROT1 * q * 198.3 + 0.37);
        float mott = A.r + F.r;
        // Vessels: a large venous network (~10 mm meshes, warped) where a mask field says, and
        // capillaries / arterioles (~1.2 mm meshes) around them: veins blue-purple, arteries red.
        float mask = smoothstep(-0.25, 0.15, A.a);
        float big = clamp(detail.y * ridge(A.g, 0.03) * mask, 0.0, 1.0);
        float small = clamp(detail.y * 0.6 * ridge(F.a, 0.07) * smoothstep(-0.1, 0.3, A.a), 0.0, 1.0);
        // Lobules: ~1.2 mm cells with darker borders (where |F.g| is small), finer granules.
        float cell = 1.0 - smoothstep(0.0, 0.25, abs(F.g));
        albedo *= max(1.0 + detail.x * mott - detail.z * (0.45 * cell - 0.23 * F.r), 0.05);
        albedo *= mix(vec3(1.0), vessel_rgb, big) * mix(vec3(1.0), vec3(0.85, 0.22, 0.25), small);
        float vess = max(big, small);
        // Relief from the same fields: folds and lobules (macro), the fine grain of the serosa
        // (0.4 mm and finer, a share of the macro height: what diffuse shading shows of the
        // surface at working distance) and the micro-relief under the wet film.
        float grain = MESO * relief.x * smoothstep(-0.3, 0.3, A.r);  // in patches
        float h = relief.x * (A.b - 0.6 * detail.z * cell + 0.5 * vess) * (1.0 - 0.7 * wet)
                + (grain + relief.y) * F.b * (1.0 - wet);
        // Bump mapping on unparametrised surfaces (Mikkelsen 2010): the height's screen-space
        // derivatives tilt the normal; no tangents needed.
        vec3 dpx = dFdx(w_pos);
        vec3 dpy = dFdy(w_pos);
        vec3 r1 = cross(dpy, ng);
        vec3 r2 = cross(ng, dpx);
        float det = dot(dpx, r1);
        vec3 grad = sign(det) * (dFdx(h) * r1 + dFdy(h) * r2);
        n = normalize(abs(det) * ng - grad);
        sw = scatter.x;
        wrap = scatter.y;
    }
#endif
    float body = wet * film_color.a;
    albedo = mix(albedo, film_color.rgb, body);
    sw *= 1.0 - body;  // blood absorbs what the tissue would scatter back
    float nv = max(dot(n, v), 1e-3);
    float r = clamp(roughness, 0.04, 1.0);
    float cr = mix(clamp(coat_roughness, 0.02, 1.0), 0.05, wet);
    float cw = mix(coat, 1.0, wet);
    vec3 spec0 = mix(vec3(f0), albedo, metallic);
    vec3 diffuse = albedo * (1.0 - metallic) / PI;
    vec3 col = ambient * albedo;
    for (int i = 0; i < n_lights; ++i) {
        vec3 l;
        float att = 1.0;
        vec4 s = light_shape[i];
        if (s.w > 0.5) {
            l = -light_dir[i];
        } else {
            vec3 d = light_pos[i] - w_pos;
            float d2 = dot(d, d);
            l = d * inversesqrt(d2);
            att = 1.0 / d2;
            float c = dot(-l, light_dir[i]);
            if (s.x > -1.5) att *= smoothstep(s.x, s.y, c);
            if (s.z > 0.0) att *= pow(max(c, 0.0), s.z);
        }
        float nl = dot(n, l);
        // Subsurface: light entering around the point comes back reddened and softened: wrap
        // lighting on the unperturbed normal (the micro-relief does not show through it).
        float nw = sw > 0.0 ? max((dot(ng, l) + wrap) / (1.0 + wrap), 0.0) : 0.0;
        if ((nl <= 0.0 && nw <= 0.0) || att <= 0.0) continue;
        vec3 h = normalize(l + v);
        float nh = max(dot(n, h), 0.0);
        float fv = pow5(1.0 - max(dot(v, h), 0.0));
        vec3 F = spec0 + (1.0 - spec0) * fv;
        float nlp = max(nl, 0.0);
        vec3 lit = vec3(0.0);
        if (nl > 0.0) {
            vec3 base = (1.0 - F) * diffuse * (1.0 - sw) + F * (ggx(nh, r * r) * vis(nv, nl, r));
            lit = base;
            if (cw > 0.0) {
                float Fc = cw * (f0 + (1.0 - f0) * fv);
                lit = base * (1.0 - Fc) + Fc * ggx(nh, cr * cr) * vis(nv, nl, cr);
            }
            lit *= nlp;
        }
        if (sw > 0.0) lit += (1.0 - f0) * sw * diffuse * scatter_rgb * nw;
        col += light_rad[i] * att * lit;
    }
    col *= exposure;
    out_rgb = linear_out == 1 ? vec4(col, 1.0) : vec4(to_srgb(col), 1.0);
    out_depth = 1.0 / gl_FragCoord.w;
    out_id = instance_id;
}
"""


DEPTH_FRAG = """#version 330 core
void main() {}
"""


class GLError(RuntimeError):
    """An OpenGL call failed (shader compilation, framebuffer completeness)."""


@dataclass
class DrawMaterial:
    """A UsdPreviewSurface in render terms: linear ``base_color``, optional sRGB ``texture``
    (H, W, 3) uint8 with row 0 at v = 1, ``roughness``, ``metallic``, ``ior``, ``clearcoat``,
    ``clearcoat_roughness``."""

    base_color: tuple[float, float, float] = (0.18, 0.18, 0.18)
    texture: np.ndarray | None = None
    roughness: float = 0.5
    metallic: float = 0.0
    ior: float = 1.5
    clearcoat: float = 0.0
    clearcoat_roughness: float = 0.01
    # Procedural shading (all zero: none; see surgical3d.assets.textures.ShadingProfile):
    detail: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mottling, vessels, lobules
    relief_m: tuple[float, float] = (0.0, 0.0)  # macro, micro relief heights
    scatter: tuple[float, float] = (0.0, 0.0)  # subsurface weight, wrap
    vessel_rgb: tuple[float, float, float] = (0.55, 0.22, 0.42)
    scatter_rgb: tuple[float, float, float] = (1.0, 0.55, 0.5)
    detail_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # metres into the noise
    # Pooled fluid's body colour (linear) and opacity, where the mesh's film weight is > 0:
    film_color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 0.0)

    @property
    def procedural(self) -> bool:
        """Whether the fragment shader adds procedural detail, relief or scattering."""
        return any(self.detail) or any(self.relief_m) or self.scatter[0] > 0

    @property
    def f0(self) -> float:
        return ((self.ior - 1.0) / (self.ior + 1.0)) ** 2


@dataclass
class DrawMesh:
    """Triangles in world units of metres: per-vertex ``positions``, ``normals`` (V, 3) and
    ``uv`` (V, 2) or None, ``indices`` (T, 3) uint32, ``model`` (4, 4) object → world, and
    ``film`` (V,) the pooled-fluid weight in [0, 1] or None (dry); ``double_sided`` False lets the
    rasteriser cull back faces (only for closed, outward-wound meshes seen from outside)."""

    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray | None
    indices: np.ndarray
    material: DrawMaterial
    instance_id: int
    model: np.ndarray
    film: np.ndarray | None = None
    double_sided: bool = True


@dataclass
class DrawLight:
    """``kind`` "local" (point / sphere, optionally shaped) or "distant"; ``radiance`` RGB
    (intensity × colour); ``position`` and emission ``direction`` in world metres; the cone as
    ``cos_outer`` / ``cos_inner`` (no cone: -2) and the ``focus`` exponent."""

    kind: str
    radiance: np.ndarray
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    cos_outer: float = -2.0
    cos_inner: float = -2.0
    focus: float = 0.0


@dataclass
class DrawScene:
    meshes: list[DrawMesh]
    lights: list[DrawLight]
    ambient: np.ndarray = field(default_factory=lambda: np.zeros(3))
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)


def projection_from_K(K: np.ndarray, width: int, height: int, znear: float, zfar: float) -> np.ndarray:
    """Clip-space matrix for OpenCV camera coordinates (x right, y down, z forward): the
    point at pixel (u, v) of K lands on window position (u + 0.5, v + 0.5), whose centre
    OpenGL samples, with image row v in framebuffer row v."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 2] = 2.0 * (cx + 0.5) / width - 1.0
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = 2.0 * (cy + 0.5) / height - 1.0
    P[2, 2] = (zfar + znear) / (zfar - znear)
    P[2, 3] = -2.0 * zfar * znear / (zfar - znear)
    P[3, 2] = 1.0
    return P


# --------------------------------------------------------------------------------------------
# The process's context


NOISE_SIZE = 128  # texels per edge of each noise volume
NOISE_SEED = 13

#: The two noise volumes the procedural detail reads, one trilinear-mipmapped fetch each (on
#: llvmpipe every 3D fetch costs about as much as the rest of the tissue shading, so the octaves
#: are summed here, once per process, not per pixel). Per channel, its bands as (cycles per tile,
#: weight): log-normal bands half an octave wide, each of unit variance, independent. The shader
#: reads the coarse volume in tiles of 40 mm (bands of 10, 3.3 and 1.25 mm wavelength) and the
#: fine one, turned against it, in tiles of 5 mm (1.25, 0.42 and 0.16 mm); mipmapping fades the
#: bands finer than a pixel, band by band.
COARSE_BANDS: tuple[tuple[tuple[float, float], ...], ...] = (
    ((4, 0.6), (12, 0.6), (32, 0.8)),  # r: albedo mottling, coarse half
    ((4, 1.0), (12, 0.35)),  # g: the large vessel network (its zero crossings), warped
    ((4, 2.0), (12, 1.2), (32, 0.8)),  # b: macro relief (folds, lobules)
    ((4, 1.0),),  # a: where vessels show
)
FINE_BANDS: tuple[tuple[tuple[float, float], ...], ...] = (
    ((12, 1.0), (32, 0.8)),  # r: albedo mottling, fine half; granules
    ((4, 1.0),),  # g: lobule / serosa cells (dark borders at its zero crossings)
    ((12, 1.0), (32, 0.72)),  # b: micro relief under the wet film
    ((4, 1.0), (12, 0.3)),  # a: capillary network (~1.2 mm meshes)
)


def band_gains(bands) -> tuple[float, ...]:
    """Per channel the std of its weighted band sum (the volume stores each channel normalised;
    the shader multiplies it back)."""
    return tuple(float(np.sqrt(sum(w * w for _, w in ch))) for ch in bands)


def noise_volume(bands=COARSE_BANDS, n: int = NOISE_SIZE, seed: int = NOISE_SEED) -> np.ndarray:
    """(n, n, n, 4) uint8: four independent tiling noise fields, channel ``c`` the sum of the
    bands ``bands[c]`` (see :data:`COARSE_BANDS`), normalised to 128 +- 127 at +-3 sigma (so the
    shader's ``2 t - 1`` has std 1/3). Two channels per inverse FFT (the real and imaginary
    parts of filtered complex white noise are independent). Fixed: the same bytes in every
    process."""
    rng = np.random.default_rng(seed)
    k = (np.fft.fftfreq(n) * n).astype(np.float32)
    kk = np.sqrt(k[:, None, None] ** 2 + k[None, :, None] ** 2 + k[None, None, :] ** 2)
    log_k = np.log2(np.maximum(kk, 1e-6))

    def band(cycles: float) -> np.ndarray:
        b = np.exp(-((log_k - np.log2(cycles)) ** 2) / (2 * 0.5**2)).astype(np.float32)
        b[0, 0, 0] = 0.0
        return b / np.sqrt((b * b).mean())  # unit variance for unit white noise

    cache: dict[float, np.ndarray] = {}
    out = np.empty((n, n, n, 4), np.uint8)
    for pair in ((0, 1), (2, 3)):
        # White noise drawn in the frequency domain (uniform: the band filters make it Gaussian);
        # of one draw, the real part of one channel's filtered field and the imaginary part of
        # the other's are independent, so a pair costs one draw and two inverse FFTs.
        z = rng.random((2, n, n, n), dtype=np.float32) - np.float32(0.5)
        white = z[0] + 1j * z[1]
        for c, part in zip(pair, (np.real, np.imag), strict=True):
            power = sum(w * w * cache.setdefault(cyc, band(cyc)) ** 2 for cyc, w in bands[c])
            f = part(np.fft.ifftn(white * np.sqrt(power)))
            f /= f.std()
            out[..., c] = np.clip(np.rint(127.5 + 127.0 * f / 3.0), 0, 255).astype(np.uint8)
    return out


def surface_source(detail: bool) -> str:
    """:data:`SURFACE_FRAG` with its constants filled in; ``detail``: with the procedural detail
    (the program of materials with :attr:`DrawMaterial.procedural`), else without."""
    src = SURFACE_FRAG.replace("MAX_LIGHTS", str(MAX_LIGHTS))
    src = src.replace("#version 330 core\n", f"#version 330 core\n#define DETAIL {int(detail)}\n", 1)
    for name, bands in (("COARSE_GAINS", COARSE_BANDS), ("FINE_GAINS", FINE_BANDS)):
        src = src.replace(name, ", ".join(f"{g:.6f}" for g in band_gains(bands)))
    return src


def _create_platform(backend: str):
    """An offscreen context from pyrender's platform classes (EGL or OSMesa); its default
    framebuffer is unused (8x8), everything renders into our framebuffer objects."""
    if backend == "egl":
        from pyrender.platforms.egl import EGLPlatform

        platform = EGLPlatform(8, 8)
    else:
        from pyrender.platforms.osmesa import OSMesaPlatform

        platform = OSMesaPlatform(8, 8)
    platform.init_context()
    platform.make_current()
    return platform


def _compile(kind: int, source: str) -> int:
    from OpenGL import GL

    sh = GL.glCreateShader(kind)
    GL.glShaderSource(sh, source)
    GL.glCompileShader(sh)
    if not GL.glGetShaderiv(sh, GL.GL_COMPILE_STATUS):
        raise GLError(f"shader compilation failed: {GL.glGetShaderInfoLog(sh).decode(errors='replace')}")
    return sh


def _link(vert: str, frag: str) -> int:
    from OpenGL import GL

    prog = GL.glCreateProgram()
    shaders = [_compile(GL.GL_VERTEX_SHADER, vert), _compile(GL.GL_FRAGMENT_SHADER, frag)]
    for sh in shaders:
        GL.glAttachShader(prog, sh)
    GL.glLinkProgram(prog)
    if not GL.glGetProgramiv(prog, GL.GL_LINK_STATUS):
        raise GLError(f"shader link failed: {GL.glGetProgramInfoLog(prog).decode(errors='replace')}")
    for sh in shaders:
        GL.glDeleteShader(sh)
    return prog


class Rasterizer:
    """The process's one GL context, program and framebuffers (pyrender's EGL teardown
    terminates the display every context shares, so there is one per process, freed at exit).
    Use :func:`rasterizer`."""

    def __init__(self, backend: str):
        from OpenGL import GL

        self.backend = backend
        self._platform = _create_platform(backend)
        # Two programs of one shader: with and without the procedural detail, so that plain
        # materials (instruments, user meshes without a profile) do not pay for it.
        self.programs = {True: _link(VERT, surface_source(True)), False: _link(VERT, surface_source(False))}
        self.program = self.programs[True]
        self.depth_program = _link(VERT, DEPTH_FRAG)
        self._loc: dict[tuple[int, str], int] = {}
        self._depth_loc = {n: GL.glGetUniformLocation(self.depth_program, n) for n in ("M", "P", "V")}
        self._fbo: dict[tuple, tuple[int, list[int]]] = {}
        self._cull_state: Any = None  # the front winding culling is on for; None: off
        self._layers: dict[int, list[int]] = {}  # base_layer framebuffers -> their renderbuffers
        self.renderer_string = GL.glGetString(GL.GL_RENDERER).decode(errors="replace")
        GL.glPixelStorei(GL.GL_PACK_ALIGNMENT, 1)
        GL.glPixelStorei(GL.GL_UNPACK_ALIGNMENT, 1)
        self._vao = GL.glGenVertexArrays(1)
        GL.glActiveTexture(GL.GL_TEXTURE1)
        self._noise_coarse = self._noise_texture(COARSE_BANDS, NOISE_SEED)
        GL.glActiveTexture(GL.GL_TEXTURE2)
        self._noise_fine = self._noise_texture(FINE_BANDS, NOISE_SEED + 1)
        GL.glActiveTexture(GL.GL_TEXTURE0)

    def _noise_texture(self, bands, seed: int) -> int:
        from OpenGL import GL

        vol = np.ascontiguousarray(noise_volume(bands, seed=seed))
        n = vol.shape[0]
        tex = GL.glGenTextures(1)
        GL.glBindTexture(GL.GL_TEXTURE_3D, tex)
        GL.glTexImage3D(GL.GL_TEXTURE_3D, 0, GL.GL_RGBA8, n, n, n, 0, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE, vol)
        GL.glGenerateMipmap(GL.GL_TEXTURE_3D)
        GL.glTexParameteri(GL.GL_TEXTURE_3D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR_MIPMAP_LINEAR)
        GL.glTexParameteri(GL.GL_TEXTURE_3D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR)
        # Isotropic filtering of a 3D volume sliced by a 2D surface blurs more than the surface
        # needs: half a level sharper keeps the finest band's contrast (>= 4 texels per cycle,
        # so it does not alias).
        GL.glTexParameterf(GL.GL_TEXTURE_3D, GL.GL_TEXTURE_LOD_BIAS, -0.5)
        for wrap in (GL.GL_TEXTURE_WRAP_S, GL.GL_TEXTURE_WRAP_T, GL.GL_TEXTURE_WRAP_R):
            GL.glTexParameteri(GL.GL_TEXTURE_3D, wrap, GL.GL_REPEAT)
        return int(tex)

    def loc(self, name: str) -> int:
        """The location of uniform ``name`` in the program in use (:meth:`_use`)."""
        from OpenGL import GL

        key = (self.program, name)
        if key not in self._loc:
            self._loc[key] = GL.glGetUniformLocation(self.program, name)
        return self._loc[key]

    def _use(self, program: int) -> None:
        from OpenGL import GL

        GL.glUseProgram(program)
        self.program = program

    # -- framebuffers ------------------------------------------------------------------------
    def framebuffer(self, width: int, height: int, samples: int, float_color: bool = False) -> int:
        """A framebuffer of (RGBA8, R32F depth, R16UI id, 32F depth buffer), or with
        ``samples`` > 0 a multisampled one of colour and depth buffer only; ``float_color``:
        RGBA32F colour (the meter's linear light); cached by size."""
        from OpenGL import GL

        key = (width, height, samples, float_color)
        if key in self._fbo:
            return self._fbo[key][0]
        for k in [k for k in self._fbo if k[2:] == key[2:]]:  # one per kind: drop other sizes
            fbo, rbs = self._fbo.pop(k)
            GL.glDeleteFramebuffers(1, [fbo])
            GL.glDeleteRenderbuffers(len(rbs), rbs)
        fbo = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        rgba = GL.GL_RGBA32F if float_color else GL.GL_RGBA8
        formats = [rgba] if samples else [rgba, GL.GL_R32F, GL.GL_R16UI]
        rbs = []
        for i, fmt in enumerate([*formats, GL.GL_DEPTH_COMPONENT32F]):
            rb = GL.glGenRenderbuffers(1)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
            if samples:
                GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, fmt, width, height)
            else:
                GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, width, height)
            att = GL.GL_DEPTH_ATTACHMENT if fmt == GL.GL_DEPTH_COMPONENT32F else GL.GL_COLOR_ATTACHMENT0 + i
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, att, GL.GL_RENDERBUFFER, rb)
            rbs.append(rb)
        status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
        if status != GL.GL_FRAMEBUFFER_COMPLETE:
            raise GLError(f"framebuffer {width}x{height} (samples {samples}) incomplete: 0x{int(status):x}")
        self._fbo[key] = (fbo, rbs)
        return fbo

    # -- scene upload --------------------------------------------------------------------------
    def upload(self, scene: DrawScene) -> list[dict[str, Any]]:
        """Buffers and textures of every mesh (freed by :meth:`release`)."""
        from OpenGL import GL

        GL.glBindVertexArray(self._vao)
        textures: dict[int, int] = {}
        items = []
        for m in scene.meshes:
            bufs = GL.glGenBuffers(5)
            for buf, arr, target in (
                (bufs[0], m.positions, GL.GL_ARRAY_BUFFER),
                (bufs[1], m.normals, GL.GL_ARRAY_BUFFER),
                (bufs[2], m.uv, GL.GL_ARRAY_BUFFER),
                (bufs[3], m.indices, GL.GL_ELEMENT_ARRAY_BUFFER),
                (bufs[4], m.film, GL.GL_ARRAY_BUFFER),
            ):
                if arr is None:
                    continue
                dtype = np.uint32 if target == GL.GL_ELEMENT_ARRAY_BUFFER else np.float32
                data = np.ascontiguousarray(arr, dtype=dtype)
                GL.glBindBuffer(target, buf)
                GL.glBufferData(target, data.nbytes, data, GL.GL_STATIC_DRAW)
            tex = None
            t = m.material.texture
            if t is not None:
                if id(t) not in textures:
                    textures[id(t)] = self._texture(t)
                tex = textures[id(t)]
            M = np.asarray(m.model, np.float64)
            Nm = np.linalg.inv(M[:3, :3]).T
            obj_scale = abs(float(np.linalg.det(M[:3, :3]))) ** (1.0 / 3.0)
            lo, hi = m.positions.min(0), m.positions.max(0)
            centre = M[:3, :3] @ ((lo + hi) / 2) + M[:3, 3]
            box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            items.append(
                {
                    "mesh": m,
                    "bufs": bufs,
                    "tex": tex,
                    # Single-sided meshes cull their backs. The OpenCV projection flips y, so a
                    # counter-clockwise (outward) triangle is clockwise in the window; a mirroring
                    # model matrix flips it back.
                    "cull": None if m.double_sided else (GL.GL_CW if np.linalg.det(M[:3, :3]) > 0 else GL.GL_CCW),
                    "count": int(m.indices.size),
                    "M": M.astype(np.float32),
                    "N": Nm.astype(np.float32),
                    "obj_scale": obj_scale,
                    "centre": centre,
                    "corners": np.c_[box @ M[:3, :3].T + M[:3, 3], np.ones(8)],  # world, homogeneous
                }
            )
        return items

    def _texture(self, img: np.ndarray) -> int:
        from OpenGL import GL

        img = np.ascontiguousarray(img, dtype=np.uint8)
        tex = GL.glGenTextures(1)
        GL.glBindTexture(GL.GL_TEXTURE_2D, tex)
        GL.glTexImage2D(
            GL.GL_TEXTURE_2D, 0, GL.GL_SRGB8, img.shape[1], img.shape[0], 0, GL.GL_RGB, GL.GL_UNSIGNED_BYTE, img
        )
        GL.glGenerateMipmap(GL.GL_TEXTURE_2D)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MIN_FILTER, GL.GL_LINEAR_MIPMAP_LINEAR)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_MAG_FILTER, GL.GL_LINEAR)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_S, GL.GL_REPEAT)
        GL.glTexParameteri(GL.GL_TEXTURE_2D, GL.GL_TEXTURE_WRAP_T, GL.GL_REPEAT)
        return int(tex)

    def release(self, items: list[dict[str, Any]]) -> None:
        from OpenGL import GL

        texs = {it["tex"] for it in items if it["tex"] is not None}
        for it in items:
            GL.glDeleteBuffers(5, it["bufs"])
        if texs:
            GL.glDeleteTextures(len(texs), sorted(texs))

    # -- drawing -------------------------------------------------------------------------------
    def _set_frame_uniforms(
        self,
        scene: DrawScene,
        P: np.ndarray,
        V: np.ndarray,
        cam_pos: np.ndarray,
        exposure: tuple[float, float, float] = (1.0, 1.0, 1.0),
        linear_out: bool = False,
    ) -> None:

        if len(scene.lights) > MAX_LIGHTS:
            raise GLError(f"{len(scene.lights)} lights in the scene; the renderer takes at most {MAX_LIGHTS}")
        for program in (self.programs[False], self.programs[True]):  # ends with the detail one in use
            self._use(program)
            self._frame_uniforms(scene, P, V, cam_pos, exposure, linear_out)

    def _frame_uniforms(
        self,
        scene: DrawScene,
        P: np.ndarray,
        V: np.ndarray,
        cam_pos: np.ndarray,
        exposure: tuple[float, float, float],
        linear_out: bool,
    ) -> None:
        from OpenGL import GL

        GL.glUniformMatrix4fv(self.loc("P"), 1, GL.GL_TRUE, P.astype(np.float32))
        GL.glUniformMatrix4fv(self.loc("V"), 1, GL.GL_TRUE, V.astype(np.float32))
        GL.glUniform3f(self.loc("cam_pos"), *map(float, cam_pos))
        GL.glUniform3f(self.loc("ambient"), *map(float, scene.ambient))
        GL.glUniform1i(self.loc("n_lights"), len(scene.lights))
        GL.glUniform1i(self.loc("albedo_tex"), 0)
        GL.glUniform1i(self.loc("noise_coarse"), 1)
        GL.glUniform1i(self.loc("noise_fine"), 2)
        GL.glActiveTexture(GL.GL_TEXTURE1)
        GL.glBindTexture(GL.GL_TEXTURE_3D, self._noise_coarse)
        GL.glActiveTexture(GL.GL_TEXTURE2)
        GL.glBindTexture(GL.GL_TEXTURE_3D, self._noise_fine)
        GL.glActiveTexture(GL.GL_TEXTURE0)
        GL.glUniform3f(self.loc("exposure"), *map(float, exposure))
        GL.glUniform1i(self.loc("linear_out"), 1 if linear_out else 0)
        for i, lt in enumerate(scene.lights):
            GL.glUniform3f(self.loc(f"light_pos[{i}]"), *map(float, lt.position))
            d = np.asarray(lt.direction, np.float64)
            GL.glUniform3f(self.loc(f"light_dir[{i}]"), *map(float, d / np.linalg.norm(d)))
            GL.glUniform3f(self.loc(f"light_rad[{i}]"), *map(float, lt.radiance))
            GL.glUniform4f(
                self.loc(f"light_shape[{i}]"),
                float(lt.cos_outer),
                float(lt.cos_inner),
                float(lt.focus),
                1.0 if lt.kind == "distant" else 0.0,
            )

    @staticmethod
    def _near_first(items: list[dict[str, Any]], world2cam: np.ndarray, P: np.ndarray) -> list[dict[str, Any]]:
        """The ``items`` in the view, by the camera depth of their centres, nearest first (so the
        pre-pass's depth test rejects most hidden fragments early; both passes draw in this
        order). Out of the view: every corner of the bounding box beyond one clip plane, so no
        triangle of it can make a fragment (dropping it changes no pixel; it saves llvmpipe's
        serial vertex and binning work, which a scene's off-screen organs dominate)."""
        PV = P @ world2cam
        kept = []
        for it in items:
            c = it["corners"] @ PV.T  # (8, 4) clip coordinates
            w = c[:, 3:]
            if not ((c[:, :3] > w).all(0).any() or (c[:, :3] < -w).all(0).any()):
                kept.append(it)
        z = [float(world2cam[2, :3] @ it["centre"] + world2cam[2, 3]) for it in kept]
        return [kept[k] for k in np.argsort(z, kind="stable")]

    def _depth_prepass(self, items: list[dict[str, Any]], P: np.ndarray, world2cam: np.ndarray) -> None:
        """Fill the depth buffer only, so the shading pass (depth test LEQUAL, no depth writes)
        shades each pixel once: scenes have several fragments per covered pixel
        (`benchmarks/render.py --fragments` counts them)."""
        from OpenGL import GL

        GL.glUseProgram(self.depth_program)
        loc = self._depth_loc
        GL.glUniformMatrix4fv(loc["P"], 1, GL.GL_TRUE, P.astype(np.float32))
        GL.glUniformMatrix4fv(loc["V"], 1, GL.GL_TRUE, world2cam.astype(np.float32))
        GL.glBindVertexArray(self._vao)
        GL.glDisableVertexAttribArray(1)
        GL.glDisableVertexAttribArray(2)
        GL.glDisableVertexAttribArray(3)
        for it in items:
            self._cull(it)
            GL.glUniformMatrix4fv(loc["M"], 1, GL.GL_TRUE, it["M"])
            GL.glBindBuffer(GL.GL_ARRAY_BUFFER, it["bufs"][0])
            GL.glEnableVertexAttribArray(0)
            GL.glVertexAttribPointer(0, 3, GL.GL_FLOAT, GL.GL_FALSE, 0, None)
            GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, it["bufs"][3])
            GL.glDrawElements(GL.GL_TRIANGLES, it["count"], GL.GL_UNSIGNED_INT, None)
        self._use(self.programs[True])

    def _cull(self, it: dict[str, Any]) -> None:
        """Back-face culling on for a single-sided item (its front winding), off otherwise."""
        from OpenGL import GL

        want = it.get("cull")
        if want == self._cull_state:
            return
        if want is None:
            GL.glDisable(GL.GL_CULL_FACE)
        else:
            GL.glEnable(GL.GL_CULL_FACE)
            GL.glCullFace(GL.GL_BACK)
            GL.glFrontFace(want)
        self._cull_state = want

    def _draw_items(self, items: list[dict[str, Any]]) -> None:
        from OpenGL import GL

        GL.glBindVertexArray(self._vao)
        for it in items:
            self._cull(it)
            m: DrawMesh = it["mesh"]
            mat = m.material
            if self.program != self.programs[mat.procedural]:
                self._use(self.programs[mat.procedural])
            GL.glUniformMatrix4fv(self.loc("M"), 1, GL.GL_TRUE, it["M"])
            GL.glUniformMatrix3fv(self.loc("N"), 1, GL.GL_TRUE, it["N"])
            GL.glUniform3f(self.loc("base_color"), *map(float, mat.base_color))
            GL.glUniform1f(self.loc("roughness"), float(mat.roughness))
            GL.glUniform1f(self.loc("metallic"), float(mat.metallic))
            GL.glUniform1f(self.loc("f0"), float(mat.f0))
            GL.glUniform1f(self.loc("coat"), float(mat.clearcoat))
            GL.glUniform1f(self.loc("coat_roughness"), float(mat.clearcoat_roughness))
            GL.glUniform1ui(self.loc("instance_id"), int(m.instance_id))
            GL.glUniform1f(self.loc("obj_scale"), float(it["obj_scale"]))
            if mat.procedural:
                GL.glUniform3f(self.loc("detail"), *map(float, mat.detail))
                GL.glUniform2f(self.loc("relief"), *map(float, mat.relief_m))
                GL.glUniform2f(self.loc("scatter"), *map(float, mat.scatter))
                GL.glUniform3f(self.loc("vessel_rgb"), *map(float, mat.vessel_rgb))
                GL.glUniform3f(self.loc("scatter_rgb"), *map(float, mat.scatter_rgb))
                GL.glUniform3f(self.loc("detail_offset"), *map(float, mat.detail_offset))
            GL.glUniform1i(self.loc("has_texture"), 1 if it["tex"] is not None else 0)
            if it["tex"] is not None:
                GL.glActiveTexture(GL.GL_TEXTURE0)
                GL.glBindTexture(GL.GL_TEXTURE_2D, it["tex"])
            GL.glUniform4f(self.loc("film_color"), *map(float, mat.film_color))
            for loc, buf, size in (
                (0, it["bufs"][0], 3),
                (1, it["bufs"][1], 3),
                (2, it["bufs"][2], 2),
                (3, it["bufs"][4], 1),
            ):
                if loc == 2 and m.uv is None:
                    GL.glDisableVertexAttribArray(2)
                    GL.glVertexAttrib2f(2, 0.0, 0.0)
                    continue
                if loc == 3 and m.film is None:  # dry: a constant 0
                    GL.glDisableVertexAttribArray(3)
                    GL.glVertexAttrib1f(3, 0.0)
                    continue
                GL.glBindBuffer(GL.GL_ARRAY_BUFFER, buf)
                GL.glEnableVertexAttribArray(loc)
                GL.glVertexAttribPointer(loc, size, GL.GL_FLOAT, GL.GL_FALSE, 0, None)
            GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, it["bufs"][3])
            GL.glDrawElements(GL.GL_TRIANGLES, it["count"], GL.GL_UNSIGNED_INT, None)

    def _pass(
        self,
        scene: DrawScene,
        items: list[dict[str, Any]],
        K: np.ndarray,
        world2cam: np.ndarray,
        width: int,
        height: int,
        znear: float,
        zfar: float,
        exposure: tuple[float, float, float],
        fbo: int,
        base: int | None = None,
    ) -> np.ndarray:
        """The single-sampled pass into ``fbo``: cleared (or ``base`` copied in), the depth
        pre-pass, then shading with LEQUAL; returns the projection."""
        from OpenGL import GL

        P = projection_from_K(K, width, height, znear, zfar)
        cam_pos = np.linalg.inv(world2cam)[:3, 3]
        self._set_frame_uniforms(scene, P, world2cam, cam_pos, exposure)
        GL.glViewport(0, 0, width, height)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDepthMask(GL.GL_TRUE)
        GL.glDisable(GL.GL_CULL_FACE)
        self._cull_state = None
        GL.glDisable(GL.GL_BLEND)
        bg = np.array([*scene.background, 1.0], np.float32)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        GL.glDisable(GL.GL_MULTISAMPLE)
        if base is None:
            GL.glDrawBuffers(3, [GL.GL_COLOR_ATTACHMENT0, GL.GL_COLOR_ATTACHMENT1, GL.GL_COLOR_ATTACHMENT2])
            GL.glClearBufferfv(GL.GL_COLOR, 0, bg)
            GL.glClearBufferfv(GL.GL_COLOR, 1, np.zeros(4, np.float32))
            GL.glClearBufferuiv(GL.GL_COLOR, 2, np.zeros(4, np.uint32))
            GL.glClearBufferfv(GL.GL_DEPTH, 0, np.ones(1, np.float32))
        else:
            # Copy the base layer's three colour targets and its depth buffer, exactly (NEAREST).
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, base)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fbo)
            for i in range(3):
                GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0 + i)
                bufs = [GL.GL_NONE] * 3
                bufs[i] = GL.GL_COLOR_ATTACHMENT0 + i
                GL.glDrawBuffers(3, bufs)
                GL.glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
            GL.glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL.GL_DEPTH_BUFFER_BIT, GL.GL_NEAREST)
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        GL.glDrawBuffers(3, [GL.GL_NONE, GL.GL_NONE, GL.GL_NONE])
        items = self._near_first(items, world2cam, P)
        self._depth_prepass(items, P, world2cam)
        GL.glDrawBuffers(3, [GL.GL_COLOR_ATTACHMENT0, GL.GL_COLOR_ATTACHMENT1, GL.GL_COLOR_ATTACHMENT2])
        GL.glDepthFunc(GL.GL_LEQUAL)
        GL.glDepthMask(GL.GL_FALSE)
        self._draw_items(items)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDepthMask(GL.GL_TRUE)
        return P

    def base_layer(
        self,
        scene: DrawScene,
        items: list[dict[str, Any]],
        K: np.ndarray,
        world2cam: np.ndarray,
        width: int,
        height: int,
        znear: float,
        zfar: float,
        exposure: tuple[float, float, float] = (1.0, 1.0, 1.0),
    ) -> int:
        """``items`` shaded once into a framebuffer of their own (colour, depth, ids, depth
        buffer) for :meth:`draw` ``base=``; free it with :meth:`delete_layer`."""
        from OpenGL import GL

        fbo = GL.glGenFramebuffers(1)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        rbs = []
        for i, fmt in enumerate([GL.GL_RGBA8, GL.GL_R32F, GL.GL_R16UI, GL.GL_DEPTH_COMPONENT32F]):
            rb = GL.glGenRenderbuffers(1)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
            GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, width, height)
            att = GL.GL_DEPTH_ATTACHMENT if i == 3 else GL.GL_COLOR_ATTACHMENT0 + i
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, att, GL.GL_RENDERBUFFER, rb)
            rbs.append(rb)
        self._layers[int(fbo)] = rbs
        self._pass(scene, items, K, world2cam, width, height, znear, zfar, exposure, int(fbo))
        return int(fbo)

    def delete_layer(self, fbo: int) -> None:
        """Free a :meth:`base_layer`."""
        from OpenGL import GL

        rbs = self._layers.pop(fbo, None)
        if rbs is not None:
            GL.glDeleteFramebuffers(1, [fbo])
            GL.glDeleteRenderbuffers(len(rbs), rbs)

    def draw(
        self,
        scene: DrawScene,
        items: list[dict[str, Any]],
        K: np.ndarray,
        world2cam: np.ndarray,
        width: int,
        height: int,
        znear: float,
        zfar: float,
        antialias: bool = False,
        exposure: tuple[float, float, float] = (1.0, 1.0, 1.0),
        base: int | None = None,
    ):
        """Render one view: (rgb (H, W, 3) uint8, depth (H, W) float32 metres with 0 = none,
        ids (H, W) uint16). ``world2cam`` is OpenCV (x right, y down, z forward); ``exposure``
        multiplies the linear colour per channel before the sRGB encoding (never depth or ids).
        ``base``: a layer from :meth:`base_layer` (the same camera and exposure) that ``items``
        are drawn over instead of a cleared frame: a static scene shaded once for many frames
        in which only ``items`` move (no antialiasing then)."""
        if base is not None and antialias:
            raise ValueError("a base layer has no multisampled colour: antialias must be off")
        from OpenGL import GL

        fbo = self.framebuffer(width, height, 0)
        self._pass(scene, items, K, world2cam, width, height, znear, zfar, exposure, fbo, base)
        depth = self._read(GL.GL_COLOR_ATTACHMENT1, width, height, GL.GL_RED, GL.GL_FLOAT, np.float32, 1)
        ids = self._read(GL.GL_COLOR_ATTACHMENT2, width, height, GL.GL_RED_INTEGER, GL.GL_UNSIGNED_SHORT, np.uint16, 1)
        if antialias:
            bg = np.array([*scene.background, 1.0], np.float32)
            items = self._near_first(items, world2cam, projection_from_K(K, width, height, znear, zfar))
            ms = self.framebuffer(width, height, 4)
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, ms)
            GL.glEnable(GL.GL_MULTISAMPLE)
            GL.glDrawBuffers(1, [GL.GL_COLOR_ATTACHMENT0])
            GL.glClearBufferfv(GL.GL_COLOR, 0, bg)
            GL.glClearBufferfv(GL.GL_DEPTH, 0, np.ones(1, np.float32))
            self._draw_items(items)
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, ms)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, fbo)
            GL.glReadBuffer(GL.GL_COLOR_ATTACHMENT0)
            GL.glDrawBuffers(1, [GL.GL_COLOR_ATTACHMENT0])
            GL.glBlitFramebuffer(0, 0, width, height, 0, 0, width, height, GL.GL_COLOR_BUFFER_BIT, GL.GL_NEAREST)
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        rgba = self._read(GL.GL_COLOR_ATTACHMENT0, width, height, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE, np.uint8, 4)
        import cv2

        return cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB), depth, ids

    def meter(
        self,
        scene: DrawScene,
        items: list[dict[str, Any]],
        K: np.ndarray,
        world2cam: np.ndarray,
        width: int,
        height: int,
        znear: float,
        zfar: float,
        exposure: tuple[float, float, float] = (1.0, 1.0, 1.0),
    ) -> np.ndarray:
        """The view's linear colour (height, width, 3) float32, unclipped, for metering: the same
        shading as :meth:`draw`, at the size given (pass a K scaled to it), into a float target."""
        from OpenGL import GL

        P = projection_from_K(K, width, height, znear, zfar)
        cam_pos = np.linalg.inv(world2cam)[:3, 3]
        self._set_frame_uniforms(scene, P, world2cam, cam_pos, exposure, linear_out=True)
        GL.glViewport(0, 0, width, height)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDepthMask(GL.GL_TRUE)
        GL.glDisable(GL.GL_CULL_FACE)
        self._cull_state = None
        GL.glDisable(GL.GL_BLEND)
        fbo = self.framebuffer(width, height, 0, float_color=True)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fbo)
        GL.glDisable(GL.GL_MULTISAMPLE)
        GL.glDrawBuffers(3, [GL.GL_COLOR_ATTACHMENT0, GL.GL_COLOR_ATTACHMENT1, GL.GL_COLOR_ATTACHMENT2])
        GL.glClearBufferfv(GL.GL_COLOR, 0, np.array([*scene.background, 1.0], np.float32))
        GL.glClearBufferfv(GL.GL_COLOR, 1, np.zeros(4, np.float32))
        GL.glClearBufferuiv(GL.GL_COLOR, 2, np.zeros(4, np.uint32))
        GL.glClearBufferfv(GL.GL_DEPTH, 0, np.ones(1, np.float32))
        # No depth pre-pass: at 1/64 of the pixels the triangle setup (serial on llvmpipe) of a
        # second pass would cost more than the fragments it saves.
        self._draw_items(self._near_first(items, world2cam, P))
        rgba = self._read(GL.GL_COLOR_ATTACHMENT0, width, height, GL.GL_RGBA, GL.GL_FLOAT, np.float32, 4)
        return np.ascontiguousarray(rgba[..., :3])

    @staticmethod
    def _read(attachment: int, width: int, height: int, fmt: int, gltype: int, dtype, channels: int) -> np.ndarray:
        from OpenGL import GL

        GL.glReadBuffer(attachment)
        out = np.empty((height, width, channels) if channels > 1 else (height, width), dtype)
        GL.glReadPixels(0, 0, width, height, fmt, gltype, out.ctypes.data_as(ctypes.c_void_p))
        return out

    def delete(self) -> None:
        from OpenGL import GL

        try:
            for fbo, rbs in self._fbo.values():
                GL.glDeleteFramebuffers(1, [fbo])
                GL.glDeleteRenderbuffers(len(rbs), rbs)
            for program in self.programs.values():
                GL.glDeleteProgram(program)
        finally:
            self._fbo.clear()
            self._platform.delete_context()


_SHARED: dict[str, Rasterizer] = {}


def rasterizer(backend: str) -> Rasterizer:
    """The process's rasteriser (created on first use, freed at exit)."""
    r = _SHARED.get("r")
    if r is None:
        os.environ["PYOPENGL_PLATFORM"] = backend
        r = Rasterizer(backend)
        _SHARED["r"] = r
        atexit.register(_free)
        log.info("OpenGL renderer: %s (%s)", r.renderer_string, backend)
    return r


def _free() -> None:
    r = _SHARED.pop("r", None)
    if r is not None:
        try:
            r.delete()
        except Exception:  # the GL library may already be unloading at interpreter exit
            log.debug("GL teardown failed", exc_info=True)
