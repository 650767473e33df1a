"""`rpg_cli.stages.model_configs`: the shape config's `rpg` block as the stages read it."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from rpg_cli.errors import WeightsError
from rpg_cli.stages.model_configs import SHAPE_SUBFOLDER, read_shape_config

SHIPPED = Path(__file__).resolve().parents[1] / "src" / "rpg_cli" / "weights" / "rpg-tiny" / SHAPE_SUBFOLDER


def folder_with(tmp_path: Path, name: str, **rpg) -> str:
    cfg = yaml.safe_load((SHIPPED / "config.yaml").read_text())
    cfg["rpg"].update(rpg)
    sub = tmp_path / name / SHAPE_SUBFOLDER
    sub.mkdir(parents=True)
    (sub / "config.yaml").write_text(yaml.safe_dump(cfg))
    return str(tmp_path / name)


def test_decode_band_number_null_or_refused(tmp_path):
    assert read_shape_config(folder_with(tmp_path, "a", decode_band=0.25)).decode_band == 0.25
    # null: hierarchical decoding refines by the sign-change test alone
    assert read_shape_config(folder_with(tmp_path, "b", decode_band=None)).decode_band is None
    with pytest.raises(WeightsError, match=r"^\S*config.yaml: rpg.decode_band must be a positive number or null, got -1$"):
        read_shape_config(folder_with(tmp_path, "c", decode_band=-1))
