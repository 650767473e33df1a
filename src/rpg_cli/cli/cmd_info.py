"""`rpg info`: parameter counts per part and the checkpoint key check of a shape-weights folder."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import typer
from rich.table import Table

from rpg_cli.cli.common import emit_json, fail, run_guarded
from rpg_cli.console import CONSOLE


def _recon_info(folder: Path) -> dict[str, Any]:
    try:
        from rpg_cli.models import vggt
    except ImportError:
        return {"folder": str(folder), "skipped": "rpg_cli.models.vggt is not available in this version"}
    model = vggt.from_pretrained(folder)
    return {"folder": str(folder), "params": int(sum(p.numel() for p in model.parameters())), "ok": True}


def info(
    weights: Optional[Path] = typer.Option(
        None, "--weights", help="Shape weights folder in the Hunyuan3D-2.1 layout (default: the shipped rpg-tiny)."
    ),
    recon_weights: Optional[Path] = typer.Option(
        None, "--recon-weights", help="Reconstruction (VGGT / CA-VGGT) weights folder to check as well."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print one JSON object on stdout."),
) -> None:
    """Parameter counts per part (vae / dit / conditioner) and the key check of the weights."""

    def body() -> None:
        from rpg_cli.models.hunyuan.loader import DEFAULT_WEIGHTS, inspect_pretrained

        folder = weights
        if folder is None:
            folder = DEFAULT_WEIGHTS
            if not folder.is_dir():
                fail(f"--weights: the default rpg-tiny weights are not shipped in this version ({folder}); pass --weights DIR")
        report = inspect_pretrained(folder)
        if recon_weights is not None:
            report["recon"] = _recon_info(recon_weights)
        if json_out:
            emit_json(report)
            _exit_on_mismatch(report)
            return
        table = Table(title=f"rpg info {report['folder']}")
        for col in ("part", "parameters", "tensors", "missing", "unexpected", "mismatched"):
            table.add_column(col)
        for name, p in report["parts"].items():
            table.add_row(name, f"{p['params']:,}", str(p["tensors"]), str(len(p["missing"])),
                          str(len(p["unexpected"])), str(len(p["mismatched"])))
        CONSOLE.print(table)
        CONSOLE.print(f"checkpoint: {report['checkpoint']}")
        mode = f"multi-view (up to {report['max_views']} views)" if report["multiview"] else "single-view"
        CONSOLE.print(f"conditioning: {mode}; scale_factor {report['scale_factor']}")
        for name, p in report["parts"].items():
            for kind in ("missing", "unexpected", "mismatched"):
                for key in p[kind]:
                    CONSOLE.print(f"[bold yellow]{kind}[/] {name}: {key}", soft_wrap=True)
        if "recon" in report:
            r = report["recon"]
            CONSOLE.print(f"recon weights: {r['folder']}: " + (r.get("skipped") or f"{r['params']:,} parameters, keys ok"))
        if report["ok"]:
            CONSOLE.print("[bold green]keys ok[/]")
        _exit_on_mismatch(report)

    run_guarded(body)


def _exit_on_mismatch(report: dict[str, Any]) -> None:
    if not report["ok"]:
        bad = [f"{name}: {len(p['missing'])} missing, {len(p['unexpected'])} unexpected, {len(p['mismatched'])} mismatched"
               for name, p in report["parts"].items() if p["missing"] or p["unexpected"] or p["mismatched"]]
        fail(f"{report['checkpoint']}: key check failed ({'; '.join(bad)})")
