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


def folder_without(tmp_path: Path, name: str, key: str) -> str:
    """The shipped shape config with `rpg.<key>` removed (a checkpoint that records none)."""
    folder = folder_with(tmp_path, name)
    path = Path(folder) / SHAPE_SUBFOLDER / "config.yaml"
    cfg = yaml.safe_load(path.read_text())
    del cfg["rpg"][key]
    path.write_text(yaml.safe_dump(cfg))
    return folder


def test_decode_band_number_null_or_refused(tmp_path):
    assert read_shape_config(folder_with(tmp_path, "a", decode_band=0.25)).decode_band == 0.25
    # null: hierarchical decoding refines by the sign-change test alone
    assert read_shape_config(folder_with(tmp_path, "b", decode_band=None)).decode_band is None
    with pytest.raises(WeightsError, match=r"^\S*config.yaml: rpg.decode_band must be a positive number or null, got -1$"):
        read_shape_config(folder_with(tmp_path, "c", decode_band=-1))


def test_candidates_recorded_defaulted_or_refused(tmp_path):
    from rpg_cli.pipeline import RunParams, recommended_candidates

    assert read_shape_config(str(SHIPPED.parent)).candidates == 6  # rpg-tiny chooses among 6 samples
    one = folder_without(tmp_path, "a", "candidates")
    assert read_shape_config(one).candidates == 1  # a checkpoint that records none: one sample
    assert recommended_candidates(RunParams(images=("a.png",), weights=str(SHIPPED.parent))) == 6
    assert recommended_candidates(RunParams(weights=str(SHIPPED.parent))) == 1  # no views to choose by
    assert recommended_candidates(RunParams(images=("a.png",), init="inv", weights=str(SHIPPED.parent))) == 1
    for bad in (0, 17, 2.5, True):
        with pytest.raises(WeightsError, match=r"rpg.candidates must be an integer in 1..16"):
            read_shape_config(folder_with(tmp_path, f"c{bad}", candidates=bad))


def test_silhouette_fit_steps_recorded_defaulted_or_refused(tmp_path):
    from rpg_cli.pipeline import RunParams, recommended_fit_steps

    assert read_shape_config(str(SHIPPED.parent)).silhouette_fit_steps == 30  # rpg-tiny fits its sample
    none = folder_without(tmp_path, "a", "silhouette_fit_steps")
    assert read_shape_config(none).silhouette_fit_steps == 0  # a checkpoint that records none: no fit
    assert recommended_fit_steps(RunParams(images=("a.png",), weights=str(SHIPPED.parent))) == 30
    assert recommended_fit_steps(RunParams(weights=str(SHIPPED.parent))) == 0  # no views, no silhouettes
    for bad in (-1, 1001, 2.5, True):
        with pytest.raises(WeightsError, match=r"rpg.silhouette_fit_steps must be an integer in 0..1000"):
            read_shape_config(folder_with(tmp_path, f"f{bad}", silhouette_fit_steps=bad))
