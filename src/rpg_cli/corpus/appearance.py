"""The seeded look of a corpus shape: materials per part, textures, gloss, glass, lights.

`shape_appearance(shape, vertices, faces)` draws everything from its own `random.Random` seeded by
"rpg-appearance:<family>:<seed>", never from the geometry's generator, so turning appearance on (or
changing how it is drawn) cannot change a shape. Parts that share a colour in their family builder
(all the legs of a chair, the slats of a bench) share one material; every part listed in
`shape.glass_parts` becomes glass (low opacity, a slight tint, sharp highlights, Fresnel rim).
Materials are what the renderer draws (`rpg_cli.render.appearance`); only the choosing lives here.
"""

from __future__ import annotations

import colorsys
import math
import random

import torch

from rpg_cli.render.appearance import Appearance, DirectionalLight, Lighting, Material

Tensor = torch.Tensor
RGB = tuple[float, float, float]

# colour temperature (K) -> RGB anchors, interpolated linearly (an approximation of the Planckian locus)
_KELVIN = [(2700, (1.0, 0.70, 0.42)), (4000, (1.0, 0.82, 0.64)), (5500, (1.0, 0.93, 0.87)),
           (6500, (1.0, 0.98, 0.98)), (8000, (0.86, 0.90, 1.0)), (10000, (0.76, 0.84, 1.0))]


def _hsv(h: float, s: float, v: float) -> RGB:
    return tuple(round(float(c), 4) for c in colorsys.hsv_to_rgb(h % 1.0, min(max(s, 0.0), 1.0), min(max(v, 0.0), 1.0)))


def draw_color(rng: random.Random) -> RGB:
    """A base colour from a wide palette: near-black, near-white, greys, saturated, muted, pastel, earthy."""
    kind = rng.choices(["black", "white", "grey", "saturated", "muted", "pastel", "earth"],
                       weights=[0.11, 0.11, 0.1, 0.24, 0.22, 0.1, 0.12])[0]
    h = rng.random()
    if kind == "black":
        return _hsv(h, rng.uniform(0.0, 0.6), rng.uniform(0.02, 0.1))
    if kind == "white":
        return _hsv(h, rng.uniform(0.0, 0.08), rng.uniform(0.86, 0.98))
    if kind == "grey":
        return _hsv(h, rng.uniform(0.0, 0.06), rng.uniform(0.18, 0.8))
    if kind == "saturated":
        return _hsv(h, rng.uniform(0.65, 1.0), rng.uniform(0.5, 1.0))
    if kind == "muted":
        return _hsv(h, rng.uniform(0.12, 0.45), rng.uniform(0.25, 0.8))
    if kind == "pastel":
        return _hsv(h, rng.uniform(0.15, 0.35), rng.uniform(0.82, 0.97))
    return _hsv(rng.uniform(0.03, 0.12), rng.uniform(0.35, 0.75), rng.uniform(0.2, 0.75))


def _shade_of(c: RGB, rng: random.Random) -> RGB:
    """A darker or lighter variant of c (the second colour of a tone-on-tone texture)."""
    h, s, v = colorsys.rgb_to_hsv(*c)
    if v > 0.5 and rng.random() < 0.7:
        return _hsv(h + rng.uniform(-0.03, 0.03), s * rng.uniform(0.9, 1.2), v * rng.uniform(0.35, 0.7))
    return _hsv(h + rng.uniform(-0.03, 0.03), s * rng.uniform(0.6, 1.0), min(1.0, v * rng.uniform(1.4, 2.5) + 0.15))


def _unit(rng: random.Random) -> tuple[float, float, float]:
    z = rng.uniform(-1.0, 1.0)
    a = rng.uniform(0.0, 2 * math.pi)
    r = math.sqrt(max(0.0, 1 - z * z))
    return (round(r * math.cos(a), 5), round(r * math.sin(a), 5), round(z, 5))


def _gloss(rng: random.Random) -> tuple[float, float]:
    """(specular strength, shininess): matte, satin or glossy."""
    kind = rng.choices(["matte", "satin", "glossy"], weights=[0.35, 0.4, 0.25])[0]
    if kind == "matte":
        return rng.uniform(0.0, 0.05), rng.uniform(2.0, 10.0)
    if kind == "satin":
        return rng.uniform(0.1, 0.4), rng.uniform(8.0, 40.0)
    return rng.uniform(0.4, 0.9), math.exp(rng.uniform(math.log(40.0), math.log(300.0)))


def draw_material(rng: random.Random) -> Material:
    """An opaque material: wide-palette colour, a procedural texture (or none), matte to glossy."""
    c1 = draw_color(rng)
    tex = rng.choices(["plain", "noise", "stripes", "checker", "wood", "marble"],
                      weights=[0.34, 0.15, 0.12, 0.08, 0.16, 0.15])[0]
    axis = _unit(rng)
    offset = tuple(round(rng.uniform(-8.0, 8.0), 4) for _ in range(3))
    c2, freq, warp = c1, 4.0, 0.0
    if tex == "noise":
        c2 = _shade_of(c1, rng) if rng.random() < 0.7 else draw_color(rng)
        freq = rng.uniform(1.5, 6.0)
    elif tex == "stripes":
        c2 = draw_color(rng) if rng.random() < 0.6 else _shade_of(c1, rng)
        freq, warp = rng.uniform(1.5, 8.0), rng.choice([0.0, rng.uniform(0.1, 0.6)])
    elif tex == "checker":
        c2 = draw_color(rng) if rng.random() < 0.5 else _shade_of(c1, rng)
        freq = rng.uniform(1.5, 6.0)
    elif tex == "wood":
        if rng.random() < 0.65:  # wood-coloured
            c1 = _hsv(rng.uniform(0.05, 0.1), rng.uniform(0.35, 0.7), rng.uniform(0.45, 0.85))
        c2 = _shade_of(c1, rng)
        freq, warp = rng.uniform(2.0, 8.0), rng.uniform(0.2, 1.0)
        offset = (round(rng.uniform(-1.5, 1.5), 4), round(rng.uniform(-1.5, 1.5), 4), round(rng.uniform(-1.5, 1.5), 4))
    elif tex == "marble":
        if rng.random() < 0.5:  # light stone, dark veins
            c1 = _hsv(rng.random(), rng.uniform(0.0, 0.15), rng.uniform(0.75, 0.97))
            c2 = _hsv(rng.random(), rng.uniform(0.0, 0.4), rng.uniform(0.1, 0.45))
        else:
            c2 = _shade_of(c1, rng)
        freq, warp = rng.uniform(0.8, 3.0), rng.uniform(1.0, 4.0)
    ks, shin = _gloss(rng)
    return Material(color=c1, texture=tex, color2=c2, frequency=round(freq, 4), axis=axis, offset=offset,
                    warp=round(warp, 4), specular=round(ks, 4), shininess=round(shin, 3))


def draw_glass(rng: random.Random) -> Material:
    """Glass: low opacity, a slight tint, a sharp strong highlight, a Fresnel rim."""
    tint = _hsv(rng.random(), rng.uniform(0.0, 0.25), rng.uniform(0.8, 1.0))
    return Material(color=tint, specular=round(rng.uniform(0.6, 1.0), 4),
                    shininess=round(rng.uniform(80.0, 300.0), 3), opacity=round(rng.uniform(0.12, 0.35), 4),
                    fresnel=round(rng.uniform(0.6, 1.0), 4))


def draw_translucent(rng: random.Random) -> Material:
    """A partly transparent coloured material (tinted plastic): opacity 0.35–0.75."""
    m = draw_material(rng)
    return Material(color=m.color, texture="plain", specular=max(m.specular, 0.3), shininess=max(m.shininess, 30.0),
                    opacity=round(rng.uniform(0.35, 0.75), 4), fresnel=round(rng.uniform(0.2, 0.6), 4))


def _temperature(kelvin: float) -> RGB:
    """Approximate RGB of a light of colour temperature `kelvin` (2700–10000 K, max channel 1)."""
    k = min(max(kelvin, _KELVIN[0][0]), _KELVIN[-1][0])
    for (k0, c0), (k1, c1) in zip(_KELVIN, _KELVIN[1:]):
        if k <= k1:
            t = (k - k0) / (k1 - k0)
            return tuple(a + (b - a) * t for a, b in zip(c0, c1))
    return _KELVIN[-1][1]


def draw_lighting(rng: random.Random) -> Lighting:
    """1–3 directional lights of varied colour temperature and an ambient level 0.12–0.45.

    The key light is above the horizon of the object (+Y up, elevation 15–75°); in about a third
    of the shapes it rides with the camera (from its upper half) instead, so no view is unlit.
    Fill lights come from anywhere at a fraction of the key's intensity.
    """
    n = rng.choices([1, 2, 3], weights=[0.4, 0.4, 0.2])[0]
    key_i = rng.uniform(0.55, 0.95)
    lights = []
    for i in range(n):
        col = _temperature(math.exp(rng.uniform(math.log(2700.0), math.log(10000.0))))
        inten = key_i if i == 0 else key_i * rng.uniform(0.2, 0.55)
        color = tuple(round(c * inten, 4) for c in col)
        if i == 0 and rng.random() < 0.35:
            d = (rng.uniform(-0.7, 0.7), rng.uniform(-0.8, -0.1), -1.0)  # camera frame: y down, z forward
            lights.append(DirectionalLight(tuple(round(x, 5) for x in d), color, camera=True))
            continue
        if i == 0:
            el, az = math.radians(rng.uniform(15.0, 75.0)), rng.uniform(0.0, 2 * math.pi)
            d = (math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az))
        else:
            d = _unit(rng)
        lights.append(DirectionalLight(tuple(round(x, 5) for x in d), color))
    amb_level = rng.uniform(0.12, 0.45)
    sky = _temperature(rng.uniform(5000.0, 10000.0))
    ambient = tuple(round(amb_level * c, 4) for c in sky)
    return Lighting(lights=tuple(lights), ambient=ambient)


def _rng(family: str, seed: int) -> random.Random:
    return random.Random(f"rpg-appearance:{family}:{int(seed)}")


def shape_appearance(shape, vertices, faces) -> Appearance:
    """The seeded appearance of a corpus `Shape` for its mesh (canonical vertices [V, 3], faces [F, 3]).

    Faces take the material of the part their centroid lies on (`shape.part_id`); textures are
    evaluated in the canonical frame (tex_coords = the vertices). Deterministic in (family, seed).
    """
    v = torch.as_tensor(vertices, dtype=torch.float32)
    f = torch.as_tensor(faces, dtype=torch.long)
    rng = _rng(shape.category, shape.seed)
    lighting = draw_lighting(rng)
    glass = set(int(i) for i in shape.glass_parts)
    groups: dict[tuple, int] = {}
    part_group = []
    for i, (_, color) in enumerate(shape.parts):
        key = (tuple(float(c) for c in color), i in glass)
        part_group.append(groups.setdefault(key, len(groups)))
    materials = [draw_glass(rng) if is_glass else draw_material(rng) for (_, is_glass) in groups]
    opaque = [g for (_, is_glass), g in groups.items() if not is_glass]
    if len(opaque) >= 2 and rng.random() < 0.12:  # now and then a tinted, partly transparent part
        g = opaque[rng.randrange(len(opaque))]
        materials[g] = draw_translucent(rng)
    if f.shape[0]:
        pid = shape.part_id(v[f].mean(1))
        face_material = torch.tensor(part_group, dtype=torch.long)[pid]
    else:
        face_material = torch.zeros(0, dtype=torch.long)
    return Appearance(tuple(materials), face_material, lighting, tex_coords=v)


def mesh_appearance(seed: int, vertices, faces) -> Appearance:
    """One seeded material (never transparent) and lights for a whole mesh file, textures evaluated in
    the mesh's own frame scaled to a longest side of 2 (as the canonical cube)."""
    v = torch.as_tensor(vertices, dtype=torch.float32)
    rng = _rng("mesh", seed)
    lighting = draw_lighting(rng)
    material = draw_material(rng)
    lo, hi = v.min(0).values, v.max(0).values
    tex = (v - (lo + hi) / 2) * (2.0 / float((hi - lo).max().clamp(min=1e-12)))
    return Appearance.uniform(material, int(torch.as_tensor(faces).shape[0]), lighting=lighting, tex_coords=tex)


__all__ = ["draw_color", "draw_glass", "draw_lighting", "draw_material", "mesh_appearance", "shape_appearance"]
