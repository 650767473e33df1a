"""`rpg render MESH -o DIR`: render a mesh (or a procedural corpus object) into DIR/render_cond/."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from rpg_cli.cli.common import emit_json, run_guarded
from rpg_cli.console import CONSOLE
from rpg_cli.errors import InputError


def load_source(spec: str):
    """MESH argument -> (vertices [V, 3], faces [F, 3], vertex colours [V, 3] | None, description).

    `corpus:<category>:<seed>` builds a procedural object (mesh at 128³, its part colours); anything
    else is a mesh file (.ply/.obj/.glb/.stl), taken to be Y-up, with its colours (vertex or face
    colours, or a texture sampled at the vertices) when it has any.
    """
    return _load(spec)[:4]


def load_appearance(spec: str, seed: int = 0):
    """MESH argument -> (vertices, faces, vertex colours | None, description, Appearance).

    A corpus object gets its own seeded appearance (`rpg_cli.corpus.appearance.shape_appearance`,
    from its family and seed); a mesh file one seeded material and lights for the whole mesh, drawn
    from `seed` (`mesh_appearance`).
    """
    from rpg_cli.corpus.appearance import mesh_appearance, shape_appearance

    v, f, colors, desc, shape = _load(spec)
    app = shape_appearance(shape, v, f) if shape is not None else mesh_appearance(seed, v, f)
    return v, f, colors, desc, app


def _load(spec: str):
    if spec.startswith("corpus:"):
        from rpg_cli.corpus import make_shape

        bits = spec.split(":")
        if len(bits) != 3 or not bits[2].lstrip("-").isdigit():
            raise InputError(f"{spec}: a corpus object is written corpus:<family>:<seed>, e.g. corpus:chair:200001")
        shape = make_shape(bits[1], int(bits[2]))
        v, f = shape.mesh(128)
        return v.numpy(), f.numpy(), shape.vertex_colors(v).numpy(), f"corpus {bits[1]} seed {bits[2]}", shape
    from rpg_cli.io.mesh import load_mesh_with_colors

    v, f, colors = load_mesh_with_colors(Path(spec))  # vertex/face colours or a texture, kept in the renders
    if len(f) == 0:
        raise InputError(f"{spec}: mesh has no faces")
    return v, f, colors, spec, None


def render(
    mesh: str = typer.Argument(..., help="Mesh file (.ply/.obj/.glb/.stl, Y-up) or corpus:<category>:<seed>."),
    out: Path = typer.Option(..., "-o", "--out", help="Output folder; DIR/render_cond/ is (re)written."),
    views: int = typer.Option(24, "--views", help="Number of views."),
    protocol: str = typer.Option("bench", "--protocol", help="Camera protocol: bench (24-view benchmark) or train."),
    size: int = typer.Option(512, "--size", help="Image width and height in pixels."),
    seed: int = typer.Option(0, "--seed", help="Camera seed (and, for a mesh file, the --appearance seed)."),
    appearance: bool = typer.Option(
        False, "--appearance",
        help="Seeded materials, textures, gloss, glass and lights instead of flat colours (a corpus object's "
             "from its family and seed; a mesh file's: one material drawn from --seed)."),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
    verbose: bool = typer.Option(False, "-v", "--verbose", help="Show tracebacks of internal errors."),
) -> None:
    """Render MESH with a seeded camera protocol into DIR/render_cond/ (RGBA PNGs, transforms.json,
    mesh.ply), the layout `rpg reconstruct` reads. The mesh is normalised into [-0.5, 0.5]. Flat
    colours and one headlight unless --appearance."""

    def body() -> None:
        from rpg_cli.render import make_cameras, write_render_cond

        cams = make_cameras(protocol, views, size, seed)  # validates the flags before any heavy work
        t0 = time.perf_counter()
        app = None
        if appearance:
            v, f, colors, desc, app = load_appearance(mesh, seed)
        else:
            v, f, colors, desc = load_source(mesh)
        path = write_render_cond(out, v, f, views=views, protocol=protocol, size=size, seed=seed,
                                 colors=colors, cameras=cams, appearance=app)
        secs = time.perf_counter() - t0
        if json_out:
            emit_json({"render_cond": str(path), "source": desc, "views": views, "protocol": protocol,
                       "size": size, "seed": seed, "appearance": appearance,
                       "vertices": int(len(v)), "faces": int(len(f)),
                       "seconds": round(secs, 3)})
        else:
            look = " with its appearance" if appearance else ""
            CONSOLE.print(f"[bold green]rendered[/] {desc}{look}: {views} {protocol} views at {size}² → {path} ({secs:.1f} s)")

    run_guarded(body, verbose)
