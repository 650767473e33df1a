"""Materials, procedural 3D textures and lights for the CPU renderer (`render_views(..., appearance=...)`).

Nothing here is random: `rpg_cli.corpus.appearance` draws an `Appearance` per shape from (family,
seed); this module only says what a given one looks like.

Shading of one fragment (surface point p, two-sided unit normal n, unit direction to the camera v):

    albedo = mix(color, color2, t(p))              t: the material's procedural texture in [0, 1]
    c      = albedo · (ambient + Σ_L col_L · max(0, n·l_L))
             + Σ_L col_L · specular · max(0, n·h_L)^shininess · [n·l_L > 0]     (Blinn-Phong, h = unit(l + v))
    α      = opacity + (1 − opacity) · fresnel · (1 − |n·v|)^5                   (glass: more opaque at grazing angles)

Transparent fragments are composited front to back over the k front-most fragments of each pixel
(depth peeling, `Appearance.layers`): with the diffuse part weighted by α and the specular part not
(a highlight on glass is reflected, not filtered), p_i = α_i · diffuse_i + specular_i and

    C = Σ_i T_i · p_i,   T_0 = 1,   T_{i+1} = T_i · (1 − α_i);

an opaque fragment (α = 1) ends the list, fragments past the k-th are ignored. What is left,
T_end, is filled by `Appearance.backdrop`:
- a colour b (default white): RGB = C + T_end · b and alpha 255 wherever any surface covers the
  pixel. This is the convention of the Blender renders in ../shared/data/real: in 00a4cff3 (a glass
  shell around an inner sphere) every pixel of the silhouette has alpha 255, glass included, and the
  glass shows the white world behind it (alpha 0 pixels store RGB 255 there); only the anti-aliased
  rim has 0 < alpha < 255;
- None: straight alpha, A = 1 − T_end (pure-glass pixels get alpha < 255), RGB = C / A.

Textures are evaluated at the surface point in the object's frame (`Appearance.tex_coords`: per
vertex, interpolated with barycentrics), so a pattern sticks to the object whatever the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Optional

import torch

Tensor = torch.Tensor
RGB = tuple[float, float, float]
Vec3 = tuple[float, float, float]

TEXTURES = ("plain", "noise", "stripes", "checker", "wood", "marble")


@dataclass(frozen=True)
class Material:
    """One surface material. Colours are linear RGB in [0, 1]; lengths are in object-frame units.

    `texture` (one of TEXTURES) mixes `color` (t = 0) and `color2` (t = 1): "noise" fbm value noise,
    "stripes" bands across `axis`, "checker" 3D cells, "wood" rings around `axis`, "marble" thin veins
    across `axis` (color2 is the vein colour). `frequency`: cycles (cells, rings) per unit; `warp`:
    noise displacement of stripes / rings / veins, in cycles; `offset` shifts the pattern and its noise.
    """

    color: RGB = (0.72, 0.72, 0.72)
    texture: str = "plain"
    color2: RGB = (0.3, 0.3, 0.3)
    frequency: float = 4.0
    axis: Vec3 = (0.0, 1.0, 0.0)
    offset: Vec3 = (0.0, 0.0, 0.0)
    warp: float = 0.0
    specular: float = 0.0
    shininess: float = 32.0
    opacity: float = 1.0
    fresnel: float = 0.0

    def __post_init__(self) -> None:
        if self.texture not in TEXTURES:
            raise ValueError(f"texture must be one of {', '.join(TEXTURES)}, got {self.texture!r}")
        if not 0.0 < self.opacity <= 1.0:
            raise ValueError(f"opacity must be in (0, 1], got {self.opacity}")
        if not 0.0 <= self.fresnel <= 1.0:
            raise ValueError(f"fresnel must be in [0, 1], got {self.fresnel}")

    @property
    def transparent(self) -> bool:
        return self.opacity < 1.0


@dataclass(frozen=True)
class DirectionalLight:
    """`direction` points from the surface TOWARDS the light: in the render's world frame, or in the
    OpenCV camera frame (x right, y down, z forward) when `camera` is True (it then moves with each
    view). `color` is colour × intensity."""

    direction: Vec3
    color: RGB = (0.7, 0.7, 0.7)
    camera: bool = False


@dataclass(frozen=True)
class Lighting:
    """Directional lights plus an ambient colour. The default equals the flat renderer's `Light()`:
    a headlight from the camera's upper left, ambient 0.35, diffuse 0.7."""

    lights: tuple[DirectionalLight, ...] = (DirectionalLight((-0.35, -0.5, -1.0), (0.7, 0.7, 0.7), camera=True),)
    ambient: RGB = (0.35, 0.35, 0.35)

    def rotated(self, R: Tensor) -> "Lighting":
        """World-frame lights turned by the rotation R [3, 3] (d -> R·d); camera lights stay."""
        R = torch.as_tensor(R, dtype=torch.float32)
        out = []
        for lt in self.lights:
            if lt.camera:
                out.append(lt)
            else:
                d = R @ torch.tensor(lt.direction, dtype=torch.float32)
                out.append(replace(lt, direction=tuple(float(x) for x in d)))
        return replace(self, lights=tuple(out))


@dataclass
class Appearance:
    """What `render_views(..., appearance=...)` draws instead of flat colours.

    materials: the materials; face_material [F] int64: the material of each face; lighting;
    tex_coords [V, 3]: object-frame point of each vertex where textures are evaluated (None: the
    vertices as given to the renderer); layers: k, the front-most fragments per pixel composited when
    some material is transparent; backdrop: RGB seen through transparent surfaces (alpha stays 255
    on the object), or None for straight alpha (see the module docstring).
    """

    materials: tuple[Material, ...]
    face_material: Tensor
    lighting: Lighting = field(default_factory=Lighting)
    tex_coords: Optional[Tensor] = None
    layers: int = 6
    backdrop: Optional[RGB] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        self.materials = tuple(self.materials)
        if not self.materials:
            raise ValueError("appearance needs at least one material")
        self.face_material = torch.as_tensor(self.face_material, dtype=torch.long)
        if self.tex_coords is not None:
            self.tex_coords = torch.as_tensor(self.tex_coords, dtype=torch.float32)
        if int(self.layers) < 1:
            raise ValueError(f"layers must be >= 1, got {self.layers}")

    @classmethod
    def uniform(cls, material: Material, n_faces: int, **kw) -> "Appearance":
        """One material for every face of a mesh with `n_faces` faces."""
        return cls((material,), torch.zeros(int(n_faces), dtype=torch.long), **kw)

    def transparent(self) -> bool:
        """True when a face uses a transparent material (the renderer then peels layers)."""
        used = torch.unique(self.face_material).tolist() if self.face_material.numel() else []
        return any(self.materials[i].transparent for i in used if 0 <= i < len(self.materials))


# --- procedural noise -------------------------------------------------------------------------------
NOISE_PERIOD = 32  # lattice cells; the field repeats every 32 units of its (scaled) coordinates


@lru_cache(maxsize=1)
def _noise_volume() -> Tensor:
    """A fixed smooth periodic random field [1, 1, n+1, n+1, n+1] (zero mean, unit std; the last
    slice repeats the first so trilinear lookups wrap): white noise low-passed by a Gaussian of one
    cell in Fourier space."""
    n = NOISE_PERIOD
    g = torch.Generator().manual_seed(20_240_613)
    white = torch.randn(n, n, n, generator=g, dtype=torch.float64)
    k = torch.fft.fftfreq(n, dtype=torch.float64)
    kx, ky, kz = torch.meshgrid(k, k, k, indexing="ij")
    sigma = 1.0
    filt = torch.exp(-2.0 * (math.pi * sigma) ** 2 * (kx**2 + ky**2 + kz**2))
    vol = torch.fft.ifftn(torch.fft.fftn(white) * filt).real
    vol = (vol - vol.mean()) / vol.std()
    vol = torch.cat([vol, vol[:1]], 0)
    vol = torch.cat([vol, vol[:, :1]], 1)
    vol = torch.cat([vol, vol[:, :, :1]], 2)
    return vol.float()[None, None].contiguous()


def value_noise(q: Tensor) -> Tensor:
    """Smooth random field at points q [M, 3] (lattice units; about one feature per unit) -> [M],
    zero mean and unit standard deviation; periodic with period NOISE_PERIOD on each axis."""
    n = NOISE_PERIOD
    if q.shape[0] == 0:
        return q.new_zeros(0)
    grid = torch.remainder(q, n) / n * 2.0 - 1.0
    out = torch.nn.functional.grid_sample(_noise_volume(), grid.view(1, 1, 1, -1, 3), mode="bilinear",
                                          padding_mode="border", align_corners=True)
    return out.view(-1)


_OCTAVE_SHIFT = torch.tensor([[0.0, 0.0, 0.0], [7.31, 1.73, 4.13], [2.97, 11.41, 6.67], [13.19, 5.53, 9.83],
                              [3.61, 8.27, 15.07]])


def fbm(q: Tensor, octaves: int = 4) -> Tensor:
    """Fractal sum of `value_noise` octaves (frequency ×2, amplitude ×½ each) at q [M, 3] -> [M],
    about unit standard deviation."""
    octaves = max(1, min(int(octaves), _OCTAVE_SHIFT.shape[0]))
    pts = torch.cat([q * (2.0**o) + _OCTAVE_SHIFT[o] for o in range(octaves)])
    vals = value_noise(pts).view(octaves, -1)
    amp = torch.tensor([0.5**o for o in range(octaves)])
    return (vals * amp[:, None]).sum(0) / float(amp.norm())


def _smoothstep(e0: float, e1: float, x: Tensor) -> Tensor:
    t = ((x - e0) / (e1 - e0)).clamp(0, 1)
    return t * t * (3 - 2 * t)


def texture_weight(m: Material, p: Tensor) -> Tensor:
    """The texture's mixing weight t in [0, 1] at object-frame points p [M, 3] -> [M]
    (0: `color`, 1: `color2`)."""
    if m.texture == "plain" or p.shape[0] == 0:
        return p.new_zeros(p.shape[0])
    q = p + torch.tensor(m.offset, dtype=torch.float32)
    a = torch.tensor(m.axis, dtype=torch.float32)
    a = a / a.norm().clamp(min=1e-12)
    f = float(m.frequency)
    if m.texture == "noise":
        return _smoothstep(-1.2, 1.2, fbm(q * f))
    if m.texture == "checker":
        cells = torch.floor(q * f).long().sum(-1)
        return torch.remainder(cells, 2).float()
    s = q @ a
    if m.texture == "stripes":
        x = f * s + (m.warp * fbm(q * 2.0, 3) if m.warp else 0.0)
        return _smoothstep(-0.25, 0.25, torch.sin(2 * math.pi * x))
    if m.texture == "wood":
        perp = q - s[:, None] * a
        r = perp.norm(dim=-1)  # distance from the axis through -offset
        grain = fbm(perp * 10.0 + s[:, None] * a, 2)  # streaks along the axis
        x = f * r + m.warp * fbm(q * 1.5, 3) + 0.06 * grain
        return torch.remainder(x, 1.0) ** 3
    # marble: veins where a turbulent band function crosses zero
    x = f * s + m.warp * 0.35 * fbm(q * 1.7, 5)
    return (1.0 - torch.sin(math.pi * x).abs()).clamp(0, 1) ** 6


def texture_albedo(m: Material, p: Tensor) -> Tensor:
    """Albedo [M, 3] of material m at object-frame points p [M, 3]."""
    c1 = torch.tensor(m.color, dtype=torch.float32)
    if m.texture == "plain":
        return c1.expand(p.shape[0], 3).clone()
    c2 = torch.tensor(m.color2, dtype=torch.float32)
    t = texture_weight(m, p)[:, None]
    return c1 + (c2 - c1) * t


# --- shading ------------------------------------------------------------------------------------------
def shade_fragments(app: Appearance, mat: Tensor, uvw: Tensor, n: Tensor, view_dir: Tensor,
                    R: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Shade M fragments: material index mat [M], object-frame points uvw [M, 3], unit two-sided
    normals n [M, 3] and unit directions to the camera view_dir [M, 3] (world), camera rotation R
    [3, 3] (world -> camera). Returns (diffuse colour [M, 3], specular colour [M, 3], alpha [M]);
    see the module docstring for the formulas."""
    M = mat.shape[0]
    albedo = torch.empty(M, 3)
    for i in torch.unique(mat).tolist():
        sel = (mat == i).nonzero().squeeze(1)
        albedo[sel] = texture_albedo(app.materials[i], uvw[sel])
    mats = app.materials
    ks = torch.tensor([m.specular for m in mats])[mat]
    shin = torch.tensor([m.shininess for m in mats])[mat]
    opac = torch.tensor([m.opacity for m in mats])[mat]
    fres = torch.tensor([m.fresnel for m in mats])[mat]
    irr = torch.tensor(app.lighting.ambient, dtype=torch.float32).expand(M, 3).clone()
    spec = torch.zeros(M, 3)
    for lt in app.lighting.lights:
        d = torch.tensor(lt.direction, dtype=torch.float32)
        d = d / d.norm().clamp(min=1e-12)
        if lt.camera:
            d = R.T @ d
        col = torch.tensor(lt.color, dtype=torch.float32)
        ndl = n @ d
        lit = ndl > 0
        irr += ndl.clamp(min=0)[:, None] * col
        if bool((ks > 0).any()):
            h = view_dir + d
            h = h / h.norm(dim=-1, keepdim=True).clamp(min=1e-12)
            ndh = (n * h).sum(-1).clamp(min=0)
            s = torch.where(lit & (ks > 0), ks * ndh.pow(shin), torch.zeros_like(ks))
            spec += s[:, None] * col
    diffuse = albedo * irr
    grazing = (1.0 - (n * view_dir).sum(-1).abs()).clamp(0, 1) ** 5
    alpha = torch.where(opac < 1, opac + (1 - opac) * fres * grazing, opac)
    return diffuse, spec, alpha
